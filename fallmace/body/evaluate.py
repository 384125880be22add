"""Full-body evaluation: stance x push scenarios under Unplanned, DP and the policy, the 2017 cases, profiles, filmstrips.

Every controller gets the same push phase; the abstract initial state measured
at its end (``falls.push_phase``) is the push mapping that replaces DESIGN
section 2's formula. Figures per fall: the max 20 ms impulse (N s), the
contact sequence (parts in order of first floor contact, each with its own
largest window) and the head accelerometer's peak (G).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from fallmace import sharding
from fallmace.body import falls, ik
from fallmace.body.scene import Scene, make_scene

CONTROLLERS = ("unplanned", "dp", "policy")
# The 2017 paper's Table I (max impulse, N s; Unplanned, DP, policy), for the report. Its hardware head
# accelerations (Unplanned against policy: 5.7 / 2.9 G at 3 N from two feet, 6.4 / 2.3 G at 5 N from one
# foot) came from the real robot; the simulated peaks here are the counterpart, not a reproduction.
PAPER_TABLE = {("two_feet", 3.0): (0.90, 0.58, 0.53), ("unbalanced", 5.0): (2.50, 0.53, 0.45), ("one_foot", 6.0): (2.10, 0.45, 0.43)}


@dataclasses.dataclass
class BodyRun:
    """The full-body pieces of a loaded run (``eval_run.LoadedRun``)."""

    scene: Scene
    kin: ik.Kinematics
    run: object


def make_body_run(run) -> BodyRun:
    scene = make_scene(run.spec)
    return BodyRun(scene=scene, kin=ik.make_kinematics(scene), run=run)


def run_scenarios(body: BodyRun, stance: np.ndarray, push: np.ndarray, duration_s: float = falls.DURATION_S, trace: bool = False,
                  mesh=None):
    """(B,) scenarios under the three controllers: ({controller: FallSummary}, {controller: trace}, measured s0).

    The scenarios are sharded over ``mesh`` (default: all of this process's devices), padded to a multiple of
    its devices; the padding is dropped from every result.
    """
    mesh = sharding.make_mesh() if mesh is None else mesh
    (stance, push), n = sharding.put_batch((np.asarray(stance, np.int32), np.asarray(push, np.float32)), mesh)
    sims, s0 = falls.push_phase(body.scene, stance, push)
    r = body.run
    out, traces = {}, {}
    out["unplanned"], traces["unplanned"] = falls.unplanned_falls(body.scene, sims, stance, duration_s=duration_s, trace=trace)
    (out["dp"], traces["dp"]), _ = falls.dp_falls(body.scene, body.kin, r.planner, sims, s0, stance, duration_s=duration_s, trace=trace)
    out["policy"], traces["policy"] = falls.policy_falls(body.scene, body.kin, r.net, r.model, r.params, sims, stance,
                                                         duration_s=duration_s, trace=trace)
    real = lambda tree: jax.tree.map(lambda x: np.asarray(x)[:n], tree)  # noqa: E731
    return real(out), (real(traces) if trace else traces), real(s0)


def sequence_text(names, summary, i: int) -> str:
    """'hands 0.56 > head 0.54': parts in order of first floor contact (not the initial support), with their impulses."""
    ft = summary.first_touch[i]
    order = [k for k in np.argsort(ft) if np.isfinite(ft[k]) and k < len(names)]
    items = [f"{names[k]} {summary.part_impulse[i][k]:.2f}" for k in order]
    return " > ".join(items) if items else "(no new contact)"


def scenario_rows(body: BodyRun, stance, push, results, s0) -> list[dict]:
    names = body.run.spec.part_names
    stances = body.run.spec.stances
    rows = []
    for i in range(len(stance)):
        base = {"stance": stances[int(stance[i])].name, "push_N": float(push[i]), "theta1_0": float(s0.theta1[i]),
                "dtheta1_0": float(s0.dtheta1[i]), "r1_0": float(s0.r1[i])}
        for c in CONTROLLERS:
            s = results[c]
            rows.append(base | {"controller": c, "contacts": sequence_text(names, s, i), "max_impulse": float(s.max_impulse[i]),
                                "head_peak_g": float(s.peak_accel_g[i])})
    return rows


def sweep_summary(rows: list[dict]) -> dict:
    """Mean max impulse per controller and stance, and the policy's and DP's reduction against Unplanned."""
    out = {}
    stances = list(dict.fromkeys(r["stance"] for r in rows))
    for st in stances + ["all"]:
        sub = [r for r in rows if st == "all" or r["stance"] == st]
        mean = {c: float(np.mean([r["max_impulse"] for r in sub if r["controller"] == c])) for c in CONTROLLERS}
        head = {c: float(np.mean([r["head_peak_g"] for r in sub if r["controller"] == c])) for c in CONTROLLERS}
        out[st] = {"mean_max_impulse": mean, "mean_head_peak_g": head,
                   "policy_reduction_vs_unplanned": 1 - mean["policy"] / mean["unplanned"],
                   "dp_reduction_vs_unplanned": 1 - mean["dp"] / mean["unplanned"]}
    return out
