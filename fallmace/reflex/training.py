"""Learn a fall reflex per stance in MJX by the cross-entropy method (docs/reflex.md); --resume RUN_DIR continues a run.

A reflex holds the stance until the robot falls, then plays a few keyframes of
joint-target offsets on the sagittal joint groups (``fallmace.reflex.controller``).
Each iteration samples candidate schedules per stance, runs them all on the
same randomised pushed falls in one MJX batch, and refits the search's Gaussian
to the cheapest (mean max impulse, tumbles, head peak). Writes a run directory
(``infra.run``'s lifecycle): config.json, metrics.jsonl, checkpoint.npz,
reflex.npz (the schedule kept: the lowest validation cost per stance),
reflex_curve.png and summary.json; ``fallmace eval RUN_DIR --full-body`` puts
it beside Unplanned. ``--preset cpu`` is a real run on a CPU's cores,
``--preset quick`` a smoke run.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import numpy as np

from fallmace.config import FALL_COST_FIELDS, LEGACY_PHYSICS, PhysicsConfig, migrate_run_fields, nest_fields
from fallmace.infra.run import RunDirectory, RunSpec
from fallmace.reflex.config import REFLEX_PRESETS, ReflexConfig

PROG = "fallmace reflex"

def migrate_reflex(data: dict) -> dict:
    """A reflex config (JSON) written before ``ReflexConfig.cost`` and ``ReflexConfig.run`` (2026-12-24): its cost
    fields moved into ``cost``, its run fields into ``run``."""
    return migrate_run_fields(nest_fields(data, FALL_COST_FIELDS, "cost"))


REFLEX_RUN = RunSpec(kind="reflex", config_cls=ReflexConfig, command=PROG,
                     volatile=("run",), resumable=("iterations",),
                     added_later=tuple((f"cost.{k}", getattr(ReflexConfig().cost, k)) for k in FALL_COST_FIELDS)
                     + (("run.resume", ""), ("run.cache_dir", ""), ("physics", dataclasses.asdict(LEGACY_PHYSICS))),
                     migrate=migrate_reflex)
"""A reflex search's lifecycle (``infra.run``): ``--resume`` may change only ``--iterations``."""


@functools.lru_cache(maxsize=4)
def scene_and_kinematics(robot: str, physics: PhysicsConfig | None = None):
    """One scene (and IK) per robot in a process. The rollouts are jitted with the scene as a static argument, hashed
    by identity: a second search in the same process (a resume, a merge) then reuses the compiled rollouts instead of
    compiling, or reading back from the persistent cache, a second copy of each."""
    from fallmace.body import ik
    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    scene = make_scene(load_robot(robot), physics)
    return scene, ik.make_kinematics(scene)


def run_reflex(cfg: ReflexConfig, run: RunDirectory, log=print) -> dict:
    """The search of ``cfg`` in the run directory ``run`` (continued from its checkpoint where ``run`` is a resume);
    returns the summary."""
    import jax

    from fallmace.infra.loop import TrainLoop
    from fallmace.infra.plots import reflex_curve
    from fallmace.reflex import controller, search

    scene, kin = scene_and_kinematics(cfg.robot, cfg.physics)
    n_st, n_gr = len(scene.spec.stances), kin.lo.shape[0]
    state, prior_s = search.start_state(cfg, n_st, n_gr, scene), 0.0
    if run.resumed:
        state, _, extra = run.load(state)
        state, prior_s = state.replace(iteration=int(state.iteration)), float(extra.get("train_s", 0.0))
    run.truncate_metrics(int(state.iteration))
    val = search.validation_falls(scene, cfg)  # pushed once: the baseline, the search and the kept schedule
    baseline = search.unplanned_validation(scene, cfg, val)
    names = [s.name for s in scene.spec.stances]

    def keep(st):
        """Write the schedule kept so far: a run stopped part-way leaves a usable reflex.npz."""
        best = search.unpack(st.best, cfg.keyframes, n_gr, cfg.stance_triggers(n_st))
        controller.save(run.path / controller.REFLEX_FILE, scene, kin, best,
                        {"keyframes": cfg.keyframes, "validation_cost": np.asarray(st.best_cost).tolist(),
                         "iteration": int(st.iteration)})

    loop = TrainLoop(run, cfg.iterations, int(state.iteration), 1, cfg.run.progress, "reflex", prior_s, log)

    def step(st, i):
        st, metrics = search.search_step(scene, kin, cfg, st, val)
        if "val_max_impulse" in metrics:
            keep(st)
        return st, metrics | {"wall_s": round(loop.train_s, 2)}

    def postfix(row):  # each stance's validation max impulse (N s) against Unplanned's
        shown = row.get("val_max_impulse")
        return {n: f"{v:.3f}/{u:.3f}" for n, v, u in zip(names, shown, baseline["max_impulse"])} if shown else {}

    state = loop.run_steps(state, step, postfix=postfix)
    keep(state)
    kept = search.stance_figures(search.run_candidates(scene, kin, val, np.asarray(state.best)[:, None], cfg.eval_falls,
                                                       cfg), cfg, n_st, search.head_part(scene))
    reflex_curve(run.path / "reflex_curve.png", run.rows(), names, baseline["max_impulse"])
    summary = {"stances": names, "iterations": int(state.iteration), "device": str(jax.devices()[0].platform),
               "falls_per_iteration": n_st * cfg.population * cfg.falls, "search_s": round(loop.train_s, 1),
               "validation_unplanned": baseline, "validation_reflex": kept,
               "reduction_vs_unplanned": [1 - r / u for r, u in zip(kept["max_impulse"], baseline["max_impulse"])]}
    run.write_summary(summary)
    return summary


def main(config: ReflexConfig) -> pathlib.Path:
    """Run (or, with ``config.run.resume``, continue) a reflex search; returns its run directory."""
    from fallmace.infra.run import new_run_path, run_command
    from fallmace.infra.runtime import prepare_mjx_process

    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    r = config.run
    run_dir = pathlib.Path(r.resume) if r.resume else new_run_path(r.out_dir, r.run_name, "reflex-")
    summary = run_command(REFLEX_RUN, config, run_dir, lambda run: run_reflex(run.config, run), PROG)
    change = ", ".join(f"{n} {-r:+.0%}" for n, r in zip(summary["stances"], summary["reduction_vs_unplanned"]))
    print(f"{summary['iterations']} iterations in {summary['search_s']:.0f} s on {summary['device']}; validation mean max "
          f"impulse against Unplanned: {change}")
    print(f"run directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> ReflexConfig:
    """``ReflexConfig`` from the command line (``--preset`` picks the defaults); a bad value exits with one line. With
    ``--resume RUN``, the run's own config with the flags a resume may change."""
    from fallmace.infra.run import parse_run_config

    return parse_run_config(REFLEX_RUN, args, PROG, __doc__.split("\n\n")[0], REFLEX_PRESETS, "gpu")


def cli(args=None) -> None:
    """``fallmace reflex``."""
    main(parse_cli(args))
