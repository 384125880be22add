"""Assemble one reflex from several fallmace reflex runs: per stance, the schedule of the run that did best on the
validation falls they share (docs/reflex.md).

Each stance's falls run only that stance's schedule, so a reflex may take each
stance from a different search, and with it a different trigger (a schedule of
fewer keyframes than the others repeats its last one). The runs must have
searched the same robot and validated on the same falls (same seed, validation
count, randomisation and fall length); their validation figures are then
comparable, and the choice is made on them alone, by one cost for all runs
(``cost`` below, not each
run's own). Writes a run directory that ``fallmace eval --full-body`` reads:
config.json (these settings), reflex.npz and summary.json (which run gave each
stance, and the validation figures of the assembled reflex against Unplanned).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from fallmace.config import BATCH_POSITION_RTOL, FallCostConfig, _check

SAME_FALLS = ("robot", "seed", "eval_falls", "random", "duration_s")
"""The fields of the runs' configs that must agree for their validation falls to be the same falls."""


@dataclasses.dataclass(frozen=True)
class MergeReflexConfig:
    """fallmace merge-reflex: one reflex from several fallmace reflex runs, each stance's schedule from the run that did best
    on the validation falls they share."""

    runs: tuple[str, ...] = ()
    """The fallmace reflex run directories to choose from (at least two)."""
    out: str = ""
    """The run directory to write (must not hold a reflex yet)."""
    cost: FallCostConfig = FallCostConfig(tumble_penalty=1.0, head_weight=0.01)
    """The one cost that compares the runs, of their validation figures: the mean max impulse, ``tumble_penalty``
    per tumble, ``head_weight`` x the mean head peak, ``head_contact_weight`` x the head part's mean largest window
    (runs whose summary lacks that figure are then refused, unless ``remeasure``), ``head_touch_penalty`` x the
    share of falls whose head part touched; the summaries hold no pitch or
    tilt, so ``pitch_weight`` and ``tilt_weight`` must stay 0."""
    tolerance: float = BATCH_POSITION_RTOL
    """Relative margin on the selection cost: each stance takes the earliest run (in ``runs``' order) whose cost is
    within this fraction of the lowest, so a later run wins only by more than it. Identical schedules measured on the
    same falls at different rows of one batch differ by rounding (docs/reflex.md, "Batch position"), far less than
    this; 0 picks the plain minimum. The summary lists, per stance, the runs within the tolerance of the pick."""
    remeasure: bool = False
    """Measure every run's kept schedule on the shared validation falls now (one batched MJX rollout) instead of
    reading the figures from the runs' summaries: the same falls, the same code, every figure (runs older than the
    head-contact figures included)."""

    def __post_init__(self):
        n = type(self).__name__
        if len(self.runs) < 2:
            raise ValueError(f"{n}.runs must name at least two run directories; got {list(self.runs)}")
        if not self.out:
            raise ValueError(f"{n}.out must name the run directory to write")
        for field in ("pitch_weight", "tilt_weight"):
            if getattr(self.cost, field):
                raise ValueError(f"{n}.cost.{field} must be 0 (the runs' validation figures hold no pitch or tilt); "
                                 f"got {getattr(self.cost, field)!r}")
        _check(n, "tolerance", self.tolerance, 0.0, 0.5)


def _read_run(run: pathlib.Path) -> tuple[dict, dict]:
    """(config, summary) of a finished fallmace reflex run; refused with the file that is missing or unreadable."""
    from fallmace.experiment import CONFIG_FILE
    from fallmace.reflex.controller import REFLEX_FILE

    out = []
    for name in (CONFIG_FILE, "summary.json", REFLEX_FILE):
        if not (run / name).is_file():
            raise ValueError(f"{run} is not a finished fallmace reflex run: it has no {name}")
    for name in (CONFIG_FILE, "summary.json"):
        try:
            out.append(json.loads((run / name).read_text()))
        except (OSError, ValueError) as e:
            raise ValueError(f"{run / name} is unreadable ({e})") from None
    return out[0], out[1]


def selection_costs(summary: dict, n_falls: int, cfg: MergeReflexConfig, where: str = "the run") -> np.ndarray:
    """(S,) each stance's validation cost of a run's kept schedule: mean max impulse + tumble penalty x the share of
    falls that tumbled + head weight x mean head peak + head contact weight x the head part's mean largest window
    (N s), from its summary.json."""
    v = summary["validation_reflex"]
    c = cfg.cost
    if c.head_contact_weight > 0 and "head_contact" not in v:
        raise ValueError(f"{where}'s summary.json has no head_contact figures (a search older than them); pass "
                         "--cost.head-contact-weight 0 or leave the run out")
    if c.head_touch_penalty > 0 and "head_touched" not in v:
        raise ValueError(f"{where}'s summary.json has no head_touched figures (a search older than them); pass "
                         "--cost.head-touch-penalty 0 or leave the run out")
    zeros = np.zeros(len(v["max_impulse"]))
    contact, touched = (np.asarray(v.get(k, zeros)) for k in ("head_contact", "head_touched"))
    return (np.asarray(v["max_impulse"]) + c.tumble_penalty * np.asarray(v["tumbles"]) / n_falls
            + c.head_weight * np.asarray(v["head_peak_g"]) + c.head_contact_weight * contact
            + c.head_touch_penalty * touched / n_falls)


def pick_runs(costs: np.ndarray, tolerance: float) -> tuple[np.ndarray, list[list[int]]]:
    """(pick (S,), close (S lists)): per stance (column of ``costs`` (R, S), one row per run) the earliest run whose
    cost is at most the lowest x (1 + ``tolerance``), and the runs other than the pick within that margin (the
    stances decided within the tolerance, where rounding could have swapped the pick)."""
    best = costs.min(0)
    within = costs <= best + tolerance * np.abs(best)
    pick = within.argmax(0)  # the first True of each column
    return pick, [[int(r) for r in np.flatnonzero(within[:, s]) if r != pick[s]] for s in range(costs.shape[1])]


def pad_keyframes(schedule, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(poses (S, k, G), delays (S, k)) of ``schedule`` with its last keyframe repeated up to ``k`` keyframes, each
    repeat 0 after the one before: the same targets at the same moments, whatever the trigger."""
    poses, delays = np.asarray(schedule.poses), np.asarray(schedule.delays)
    extra = k - poses.shape[1]
    return (np.concatenate([poses] + [poses[:, -1:]] * extra, 1),
            np.concatenate([delays, np.zeros((delays.shape[0], extra), delays.dtype)], 1))


def merge(cfg: MergeReflexConfig) -> dict:
    """Choose each stance's schedule, write ``cfg.out``; returns its summary."""
    from fallmace.infra.cli import write_config
    from fallmace.infra.run import write_run_kind
    from fallmace.infra.storage import atomic_write_text, claim_directory
    from fallmace.reflex import controller as reflex

    runs, out = [pathlib.Path(r) for r in cfg.runs], pathlib.Path(cfg.out)
    if (out / reflex.REFLEX_FILE).exists():
        raise ValueError(f"{out} already holds a reflex; name another --out")
    read = [_read_run(r) for r in runs]
    first = read[0][0]
    for run, (c, _) in zip(runs[1:], read[1:]):
        differ = [k for k in SAME_FALLS if c.get(k) != first.get(k)]
        if differ:
            raise ValueError(f"{run} and {runs[0]} were not validated on the same falls: their {differ} differ")
    base = [np.asarray(s["validation_unplanned"]["max_impulse"]) for _, s in read]
    for run, b in zip(runs[1:], base[1:]):
        if b.shape != base[0].shape or not np.allclose(b, base[0], rtol=1e-3):
            raise ValueError(f"{run}'s validation falls give Unplanned {b.tolist()}, {runs[0]}'s "
                             f"{base[0].tolist()}: not the same falls")
    tables = [reflex.load(r / reflex.REFLEX_FILE) for r in runs]
    metas = [m for _, m in tables]
    for run, m in zip(runs[1:], metas[1:]):
        mine = (m["robot"], m["stances"], m["groups"])
        if mine != (metas[0]["robot"], metas[0]["stances"], metas[0]["groups"]):
            raise ValueError(f"{run}'s reflex is for {mine}, {runs[0]}'s for "
                             f"{(metas[0]['robot'], metas[0]['stances'], metas[0]['groups'])}")
    n_st = len(metas[0]["stances"])
    schedules = [t for t, _ in tables]
    k = max(np.shape(t.poses)[1] for t in schedules)
    if cfg.remeasure:
        for (_, summary), figures in zip(read, remeasure(first, schedules, k)):
            summary["validation_reflex"] = figures
    costs = np.stack([selection_costs(s, int(first["eval_falls"]), cfg, str(r)) for r, (_, s) in zip(runs, read)])
    pick, close = pick_runs(costs, cfg.tolerance)
    triggers = [reflex.stance_triggers(list(schedules[r].triggers), n_st)[s] for s, r in enumerate(pick)]
    poses = np.stack([pad_keyframes(schedules[r], k)[0][s] for s, r in enumerate(pick)])
    delays = np.stack([pad_keyframes(schedules[r], k)[1][s] for s, r in enumerate(pick)])
    merged = reflex.Reflex(poses=poses, delays=delays, triggers=tuple(triggers))
    from fallmace.reflex.training import scene_and_kinematics

    scene, kin = scene_and_kinematics(first["robot"])
    sources = [str(runs[r]) for r in pick]
    figures = {key: [read[r][1]["validation_reflex"].get(key, [None] * n_st)[s] for s, r in enumerate(pick)]
               for key in ("max_impulse", "head_peak_g", "tumbles", "head_contact", "head_touched")}
    unplanned = read[0][1]["validation_unplanned"]
    summary = {"stances": metas[0]["stances"], "sources": sources, "triggers": triggers,
               "selection_cost": {str(r): c.tolist() for r, c in zip(runs, costs)},
               "tolerance": cfg.tolerance, "within_tolerance": [[str(runs[r]) for r in c] for c in close],
               "validation_unplanned": unplanned, "validation_reflex": figures,
               "reduction_vs_unplanned": [1 - r / u for r, u in zip(figures["max_impulse"], unplanned["max_impulse"])]}
    with claim_directory(out):  # one writer, as every run directory (infra.run)
        write_config(cfg, out / "config.json")
        write_run_kind(out, "reflex")
        reflex.save(out / reflex.REFLEX_FILE, scene, kin, merged,
                    {"keyframes": k, "validation_cost": costs[pick, range(n_st)].tolist(), "sources": sources})
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def remeasure(config: dict, schedules: list, k: int) -> list[dict]:
    """Per run, the validation figures (``reflex_search.stance_figures``) of its schedule on the validation falls of
    the fallmace reflex ``config`` (a config.json), all runs in one batched rollout."""
    from fallmace.config import LEGACY_PHYSICS, PhysicsConfig, RandomFallsConfig
    from fallmace.infra.cli import from_dict
    from fallmace.reflex import controller as reflex
    from fallmace.reflex import search as reflex_search
    from fallmace.reflex.config import ReflexConfig
    from fallmace.reflex.training import scene_and_kinematics

    rcfg = ReflexConfig(robot=config["robot"], seed=config["seed"], eval_falls=config["eval_falls"],
                        duration_s=config["duration_s"],
                        random=from_dict(RandomFallsConfig, config["random"], "config.random"),
                        physics=from_dict(PhysicsConfig, config.get("physics", dataclasses.asdict(LEGACY_PHYSICS)),
                                          "config.physics"))
    scene, kin = scene_and_kinematics(rcfg.robot, rcfg.physics)
    n_st, n, n_runs = len(scene.spec.stances), rcfg.eval_falls, len(schedules)
    val = reflex_search.validation_falls(scene, rcfg)  # (S x n,) in stance order
    padded = [pad_keyframes(t, k) for t in schedules]
    table = reflex.Reflex(poses=np.concatenate([p for p, _ in padded]), delays=np.concatenate([d for _, d in padded]),
                          triggers=tuple(t for s in schedules for t in reflex.stance_triggers(list(s.triggers), n_st)))
    fall = np.tile(np.arange(n_st * n), n_runs)  # run-major, then stance, then fall
    row = np.repeat(np.arange(n_runs * n_st), n)  # run r, stance s: row r * S + s
    import jax

    summary, _ = reflex.reflex_falls(scene, kin, table, jax.tree.map(lambda x: x[fall], val), row,
                                     duration_s=rcfg.duration_s)
    fig = reflex_search.stance_figures(summary, rcfg, n_runs * n_st, reflex_search.head_part(scene))
    return [{key: v[r * n_st:(r + 1) * n_st] for key, v in fig.items()} for r in range(n_runs)]


def main(cfg: MergeReflexConfig) -> dict:
    from fallmace.infra.runtime import prepare_mjx_process

    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    try:
        summary = merge(cfg)
    except ValueError as e:
        raise SystemExit(f"fallmace merge-reflex: {e}") from None
    for name, src, trig, red, close in zip(summary["stances"], summary["sources"], summary["triggers"],
                                           summary["reduction_vs_unplanned"], summary["within_tolerance"]):
        tie = f"; within {cfg.tolerance:.0%} of it: {', '.join(close)}" if close else ""
        print(f"{name}: {src} ({trig} trigger), validation mean max impulse {-red:+.0%} against Unplanned{tie}")
    print(f"reflex: {pathlib.Path(cfg.out)}  (evaluate: fallmace eval {cfg.out} --full-body)")
    return summary


def parse_cli(args=None) -> MergeReflexConfig:
    """``MergeReflexConfig`` from the command line; a bad value exits with one line that names the field."""
    from fallmace.infra.cli import parse_plain

    return parse_plain(MergeReflexConfig, args, __doc__.split("\n\n")[0], "fallmace merge-reflex")


def cli(args=None) -> None:
    """``fallmace merge-reflex``."""
    main(parse_cli(args))
