"""Pushed falls through the CPU deployment loop (``sim.loop``), and the sim-to-sim table against an MJX evaluation
of the same falls (its ``random_falls.csv``): the mean max impulse of each and the share of falls with the same
outcome class (tumbled or not, head part on the floor or not)."""

from __future__ import annotations

import csv
import io
import pathlib

import numpy as np

from fallmace import paper
from fallmace.sim.loop import CpuRobot, FallStart, run_fall

OUTCOME = ("tumbled", "head_contact")
"""The outcome class of a fall: whether it tumbled, whether the head part landed."""


def sweep_starts(robot: CpuRobot, pushes=None) -> list[FallStart]:
    """The full-body sweep's falls: every stance x ``pushes`` (N; default ``paper.SWEEP_PUSHES`` x push_scale),
    pushed 0.1 s forward (``evaluation.full_body_report.full_body``'s order)."""
    pushes = [f * robot.spec.push_scale for f in paper.SWEEP_PUSHES] if pushes is None else list(pushes)
    return [robot.sweep_start(st, f) for st in range(len(robot.spec.stances)) for f in pushes]


def deploy_falls(robot: CpuRobot, controller, starts: list[FallStart], duration_s: float, hold_s: float,
                 obs_noise: float = 0.0, delay_s: float = 0.0, seed: int = 0, log=None) -> tuple[list[dict], np.ndarray]:
    """(one row per fall, every policy query's wall time in s) of ``controller`` on ``starts`` (``run_fall``)."""
    rows, queries = [], []
    rng = np.random.default_rng(seed)
    for i, s in enumerate(starts):
        r = run_fall(robot, controller, s, duration_s, hold_s, obs_noise, delay_s, rng)
        queries.append(r["query_s"])
        rows.append({"index": i, "stance": robot.spec.stances[s.stance].name, "push_N": s.push,
                     "push_angle_deg": float(np.degrees(s.push_angle)), "controller": controller.name,
                     "max_impulse": r["max_impulse"], "head_peak_g": r["head_peak_g"], "tumbled": r["tumbled"],
                     "head_contact": r["head_contact"], "max_tilt_deg": float(np.degrees(r["max_tilt"])),
                     "contacts": r["contacts"]})
        if log is not None and (i + 1) % 50 == 0:
            log(f"  {i + 1}/{len(starts)} falls")
    return rows, (np.concatenate(queries) if queries else np.zeros(0))


def latency(query_s: np.ndarray) -> dict:
    """p50, p99 and max of the policy queries (microseconds)."""
    if query_s.size == 0:
        return {"n": 0}
    us = query_s * 1e6
    return {"n": int(us.size), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max())}


def read_mjx_rows(path: pathlib.Path, controller: str) -> list[dict]:
    """The rows of ``controller`` in an MJX evaluation's ``random_falls.csv`` (or ``full_body_sweep.csv``), in the
    set's order."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["controller"] == controller]
    if not rows:
        raise ValueError(f"{path} holds no falls of controller {controller!r}")
    return rows


def truth(value) -> bool:
    return str(value).strip().lower() in ("true", "1", "1.0")


def sim2sim(cpu: list[dict], mjx: list[dict]) -> dict:
    """The comparison of the same falls in the CPU loop and in MJX: means, the relative difference of the mean max
    impulse, the share of falls of the same outcome class, the falls that changed class, and the largest per-fall
    differences."""
    if len(cpu) != len(mjx):
        raise ValueError(f"{len(cpu)} CPU falls against {len(mjx)} MJX falls: not the same set")
    a = np.asarray([r["max_impulse"] for r in cpu], float)
    b = np.asarray([float(r["max_impulse"]) for r in mjx], float)
    same = [all(bool(c[k]) == truth(m[k]) for k in OUTCOME) for c, m in zip(cpu, mjx)]
    new_bad = {k: int(sum(bool(c[k]) and not truth(m[k]) for c, m in zip(cpu, mjx))) for k in OUTCOME}
    lost_bad = {k: int(sum(truth(m[k]) and not bool(c[k]) for c, m in zip(cpu, mjx))) for k in OUTCOME}
    worst = np.argsort(-np.abs(a - b))[:5]
    return {"n": len(cpu), "cpu_mean_max_impulse": float(a.mean()), "mjx_mean_max_impulse": float(b.mean()),
            "mean_rel_diff": float(a.mean() / b.mean() - 1.0), "median_abs_rel_diff": float(np.median(np.abs(a / b - 1.0))),
            "same_outcome": float(np.mean(same)), "new_in_cpu": new_bad, "gone_in_cpu": lost_bad,
            "cpu_head_peak_g": float(np.mean([r["head_peak_g"] for r in cpu])),
            "mjx_head_peak_g": float(np.mean([float(r["head_peak_g"]) for r in mjx])),
            "worst": [{"index": int(i), "cpu": float(a[i]), "mjx": float(b[i]), "cpu_contacts": cpu[i]["contacts"],
                       "mjx_contacts": mjx[i]["contacts"]} for i in worst]}


def csv_text(rows: list[dict]) -> str:
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    return out.getvalue()


def markdown(summary: dict) -> str:
    """The deployment run's report: the falls' figures, the query latency and, where compared, the sim-to-sim table."""
    s = summary
    lines = [f"# CPU deployment loop: {s['controller']} on {s['robot']}", "",
             f"{s['n_falls']} falls ({s['starts']}), {s['duration_s']} s each, the start pose held {s['hold_s']} s; "
             f"sensor noise {s['obs_noise']}, extra action delay {s['delay_s']} s. CPU MuJoCo (float64).", "",
             "| mean max impulse (N s) | mean head peak (G) | tumbles | head/chest on the floor |", "|---|---|---|---|",
             f"| {s['mean_max_impulse']:.4f} | {s['mean_head_peak_g']:.2f} | {s['tumbles']} | {s['head_contacts']} |"]
    lat = s.get("latency", {})
    if lat.get("n"):
        lines += ["", f"Policy queries (observation and network, one thread): {lat['n']}, p50 {lat['p50_us']:.0f} µs, "
                  f"p99 {lat['p99_us']:.0f} µs, max {lat['max_us']:.0f} µs."]
    c = s.get("sim2sim")
    if c:
        lines += ["", "## Sim to sim (the same falls in MJX)", "",
                  "| falls | CPU mean max impulse | MJX | difference | median per-fall | same outcome class | "
                  "head peak CPU / MJX (G) |", "|---|---|---|---|---|---|---|",
                  f"| {c['n']} | {c['cpu_mean_max_impulse']:.4f} | {c['mjx_mean_max_impulse']:.4f} | "
                  f"{100 * c['mean_rel_diff']:+.1f}% | {100 * c['median_abs_rel_diff']:.1f}% | {100 * c['same_outcome']:.1f}% | "
                  f"{c['cpu_head_peak_g']:.1f} / {c['mjx_head_peak_g']:.1f} |", "",
                  f"New in the CPU loop: {c['new_in_cpu']}; gone: {c['gone_in_cpu']}.", "",
                  "| fall | CPU (N s) | MJX (N s) | CPU contacts | MJX contacts |", "|---|---|---|---|---|"]
        lines += [f"| {w['index']} | {w['cpu']:.3f} | {w['mjx']:.3f} | {w['cpu_contacts']} | {w['mjx_contacts']} |"
                  for w in c["worst"]]
    return "\n".join(lines) + "\n"
