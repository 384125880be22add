"""Learn a fall reflex per stance in MJX by the cross-entropy method (docs/reflex.md); --resume RUN_DIR continues a run.

A reflex holds the stance until the robot falls, then plays a few keyframes of
joint-target offsets on the sagittal joint groups (``fallmace.body.reflex``).
Each iteration samples candidate schedules per stance, runs them all on the
same randomised pushed falls in one MJX batch, and refits the search's Gaussian
to the cheapest (mean max impulse, tumbles, head peak). Writes a run directory:
config.json, metrics.jsonl, checkpoint.npz, reflex.npz (the schedule kept: the
lowest validation cost per stance), reflex_curve.png and summary.json;
``eval.py MACE_RUN --full-body --reflex RUN_DIR`` puts it beside Unplanned, DP
and the MACE policy. ``--preset cpu`` is a real run on a CPU's cores,
``--preset quick`` a smoke run.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import pathlib
import time

import numpy as np

from fallmace.body.reflex import REFLEX_FILE
from fallmace.body.reflex_search import ReflexConfig

CHECKPOINT = "checkpoint.npz"
METRICS = "metrics.jsonl"

REFLEX_PRESETS: dict[str, tuple[str, ReflexConfig]] = {
    "gpu": ("the real run on one GPU (default): 64 candidates x 32 falls per stance, 20 iterations", ReflexConfig()),
    "cpu": ("a real run on a CPU's cores: 12 candidates x 4 falls per stance, 12 iterations, 32 falls per MJX call "
            "(about 12 min on 2 cores)",
            ReflexConfig(iterations=12, population=12, elites=3, falls=4, eval_falls=6, chunk=32)),
    "quick": ("a smoke run: 4 candidates x 2 falls per stance, 2 iterations",
              ReflexConfig(iterations=2, population=4, elites=2, falls=2, eval_falls=2)),
}
"""train_reflex.py's ``--preset`` choices: (description, config)."""


LATER_FIELDS = ("head_contact_weight", "pitch_limit", "pitch_weight")
"""Fields added after the first runs: left out of a checkpoint's identity at their defaults."""


def _identity(cfg: ReflexConfig) -> dict:
    """What a checkpoint must match to be resumed: everything but the iteration count and the printing."""
    d = dataclasses.asdict(cfg)
    for k in ("iterations", "progress", "out_dir", "run_name"):
        d.pop(k)
    defaults = {f.name: f.default for f in dataclasses.fields(ReflexConfig)}
    for field in LATER_FIELDS:
        if d[field] == defaults[field]:  # as the runs before the field had it: their checkpoints still resume
            d.pop(field)
    return json.loads(json.dumps(d, default=str))


def save_checkpoint(run_dir: pathlib.Path, cfg: ReflexConfig, state) -> None:
    from fallmace.infra.storage import atomic_savez

    atomic_savez(run_dir / CHECKPOINT, iteration=np.int64(state.iteration), mean=state.gaussian.mean,
                 std=state.gaussian.std, best=state.best, best_cost=state.best_cost,
                 identity=np.asarray(json.dumps(_identity(cfg), sort_keys=True)))


def load_checkpoint(run_dir: pathlib.Path, cfg: ReflexConfig, n_stances: int, n_params: int):
    """The search state of ``run_dir``'s checkpoint; refused if unreadable or written by another configuration."""
    from fallmace.body.reflex_search import Gaussian, SearchState

    path = run_dir / CHECKPOINT
    try:
        with np.load(path, allow_pickle=False) as z:
            saved = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001
        raise ValueError(f"checkpoint {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
    if json.loads(str(saved.get("identity", "null"))) != _identity(cfg):
        raise ValueError(f"checkpoint {path} was written by another configuration; start a new run instead")
    if saved["mean"].shape != (n_stances, n_params):
        raise ValueError(f"checkpoint {path} holds {saved['mean'].shape} parameters, not {(n_stances, n_params)}")
    return SearchState(iteration=int(saved["iteration"]), gaussian=Gaussian(mean=saved["mean"], std=saved["std"]),
                       best=saved["best"], best_cost=saved["best_cost"])


@functools.lru_cache(maxsize=4)
def _scene_and_kinematics(robot: str):
    """One scene (and IK) per robot in a process. The rollouts are jitted with the scene as a static argument, hashed
    by identity: a second search in the same process (a resume) then reuses the compiled rollouts instead of
    compiling, or reading back from the persistent cache, a second copy of each."""
    from fallmace.body import ik
    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    scene = make_scene(load_robot(robot))
    return scene, ik.make_kinematics(scene)


def run_reflex(cfg: ReflexConfig, run_dir: pathlib.Path, resume: bool = False, log=print) -> dict:
    """The search of ``cfg`` in ``run_dir`` (resumed from its checkpoint if ``resume``); returns the summary."""
    import jax

    from fallmace.body import reflex, reflex_search
    from fallmace.infra.plots import reflex_curve
    from fallmace.infra.storage import atomic_write_text
    from fallmace.learning.training import truncate_metrics

    scene, kin = _scene_and_kinematics(cfg.robot)
    n_st, n_gr = len(scene.spec.stances), kin.lo.shape[0]
    n_params = cfg.keyframes * (n_gr + 1)
    state = load_checkpoint(run_dir, cfg, n_st, n_params) if resume else None
    if state is not None:  # a row written after the checkpoint (a crash between the two) is done again: drop it
        truncate_metrics(run_dir / METRICS, state.iteration)
    t0 = time.time()
    val = reflex_search.validation_falls(scene, cfg)  # pushed once: the baseline, the search and the kept schedule
    baseline = reflex_search.unplanned_validation(scene, cfg, val)
    names = [s.name for s in scene.spec.stances]

    def keep(st):
        """Write the schedule kept so far: a run stopped part-way leaves a usable reflex.npz."""
        best = reflex_search.unpack(st.best, cfg.keyframes, n_gr, cfg.stance_triggers(n_st))
        reflex.save(run_dir / REFLEX_FILE, scene, kin, best,
                    {"keyframes": cfg.keyframes, "validation_cost": st.best_cost.tolist(), "iteration": int(st.iteration)})

    def on_iteration(st, metrics):
        metrics = metrics | {"wall_s": round(time.time() - t0, 2)}
        with open(run_dir / METRICS, "a") as f:
            f.write(json.dumps(metrics) + "\n")
        save_checkpoint(run_dir, cfg, st)
        if "val_max_impulse" in metrics:
            keep(st)
        if cfg.progress:
            shown = metrics.get("val_max_impulse")
            text = " ".join(f"{n} {v:.3f}" for n, v in zip(names, shown)) if shown else "-"
            log(f"iteration {st.iteration}/{cfg.iterations}: validation max impulse {text} "
                f"(Unplanned {' '.join(f'{v:.3f}' for v in baseline['max_impulse'])}), {metrics['wall_s']:.0f} s")

    state = reflex_search.search(scene, kin, cfg, state, on_iteration, val)
    keep(state)
    kept = reflex_search.stance_figures(
        reflex_search.run_candidates(scene, kin, val, state.best[:, None], cfg.eval_falls, cfg), cfg, n_st,
        reflex_search.head_part(scene))
    rows = [json.loads(line) for line in (run_dir / METRICS).read_text().splitlines() if line.strip()]
    reflex_curve(run_dir / "reflex_curve.png", rows, names, baseline["max_impulse"])
    summary = {"stances": names, "iterations": state.iteration, "device": str(jax.devices()[0].platform),
               "falls_per_iteration": n_st * cfg.population * cfg.falls, "search_s": round(time.time() - t0, 1),
               "validation_unplanned": baseline, "validation_reflex": kept,
               "reduction_vs_unplanned": [1 - r / u for r, u in zip(kept["max_impulse"], baseline["max_impulse"])]}
    text = json.dumps(summary, indent=2) + "\n"
    atomic_write_text(run_dir / "summary.json", text)
    return summary


def main(config: ReflexConfig, resume: str = "", given: frozenset[str] = frozenset()) -> pathlib.Path:
    """Run (or resume) a reflex search; returns its run directory. On ``resume`` the run's own config holds, except
    ``iterations`` where ``given`` (the fields set on the command line) names it: the search then goes on to it."""
    from fallmace.experiment import CONFIG_FILE
    from fallmace.infra.cli import from_dict, write_config
    from fallmace.infra.runtime import prepare_mjx_process
    from fallmace.infra.storage import DirectoryInUse, claim_directory

    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    if resume:
        run_dir = pathlib.Path(resume)
        try:
            saved = from_dict(ReflexConfig, json.loads((run_dir / CONFIG_FILE).read_text()))
        except (OSError, ValueError) as e:
            raise SystemExit(f"--resume {run_dir}: no readable {CONFIG_FILE} ({e})") from None
        if not (run_dir / CHECKPOINT).is_file():
            raise SystemExit(f"--resume {run_dir}: no {CHECKPOINT} to continue from")
        config = dataclasses.replace(saved, iterations=config.iterations if "iterations" in given else saved.iterations,
                                     progress=config.progress)
    else:
        run_dir = pathlib.Path(config.out_dir) / (config.run_name or datetime.datetime.now().strftime("reflex-%Y%m%d-%H%M%S"))
    try:
        lock = claim_directory(run_dir)
    except DirectoryInUse as e:
        raise SystemExit(f"train_reflex.py: {e}") from None
    try:
        if not resume:
            if (run_dir / CHECKPOINT).exists():
                raise SystemExit(f"{run_dir} already holds a run; pass --resume {run_dir} or another --run-name")
            write_config(config, run_dir / CONFIG_FILE)
        summary = run_reflex(config, run_dir, resume=bool(resume))
    except ValueError as e:
        raise SystemExit(f"train_reflex.py: {e}") from None
    finally:
        lock.release()
    change = ", ".join(f"{n} {-r:+.0%}" for n, r in zip(summary["stances"], summary["reduction_vs_unplanned"]))
    print(f"{summary['iterations']} iterations in {summary['search_s']:.0f} s on {summary['device']}; validation mean max "
          f"impulse against Unplanned: {change}")
    print(f"run directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> tuple[ReflexConfig, str, frozenset[str]]:
    """(config, resume, the fields the command line sets) from the command line (``--preset`` picks the defaults); a
    bad value exits with one line."""
    import argparse
    import sys

    from fallmace.infra.cli import given_fields, parse

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--resume", default="")
    known, rest = pre.parse_known_args(sys.argv[1:] if args is None else list(args))
    config = parse(ReflexConfig, REFLEX_PRESETS, "gpu", rest, description=__doc__.split("\n\n")[0],
                   prog="train_reflex.py")
    return config, known.resume, frozenset(given_fields(ReflexConfig, rest))


def cli() -> None:
    """The ``fallmace-train-reflex`` console script (same as ``python train_reflex.py``)."""
    main(*parse_cli())


if __name__ == "__main__":
    cli()
