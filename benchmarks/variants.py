"""The full-body sweep under controller and stance variants: the figures behind the choices in docs/body.md
(recorded in docs/log/body.md).

    python benchmarks/variants.py RUN_DIR [--controllers unplanned dp policy] [--settle stance hold arms legs]
                                          [--arms forward down] [--last-parts hands] [--brace on off]
                                          [--out FILE.json]

For every arm pose of the stances (``forward``: the keyframes, the authors' zero
pose with the forearms forward; ``down``: the elbows straightened, forearms
hanging), every planning controller and every ``--settle`` rule
(``controllers.SETTLE``; ``--last-parts``: nothing planned after those land), with
and without the arms braced for a hand contact (``ik.Kinematics.brace``), the
24 pushed falls of the sweep (pushes 1-8 N from each stance): mean max impulse, tumbles and mean
head peak, per stance and overall.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from fallmace.body import falls
from fallmace.experiment import load_run
from fallmace.infra.runtime import enable_compilation_cache

PUSHES = np.arange(1.0, 9.0, dtype=np.float32)


def arms_down(scene, start: falls.Starts) -> falls.Starts:
    """The starts with both elbows straight (-pi/2 from the zero pose's 90 degrees), held by their actuators."""
    m = scene.mj_model
    act_adr = list(m.jnt_qposadr[m.actuator_trnid[:, 0]])
    qpos, ctrl = np.array(start.qpos), np.array(start.ctrl)
    for name in ("l_hand", "r_hand"):
        adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]
        qpos[:, adr] = -np.pi / 2
        ctrl[:, act_adr.index(adr)] = -np.pi / 2
    return start.replace(qpos=qpos, ctrl=ctrl)


def figures(summary, n_stances: int) -> dict:
    j, t, g = (np.asarray(x) for x in (summary.max_window_impulse, summary.tumbled, summary.peak_accel_g))
    per = np.split(np.arange(len(j)), n_stances)
    return {"mean_max_impulse": float(j.mean()), "tumbles": int(t.sum()), "mean_head_peak_g": float(g.mean()),
            "per_stance": [{"mean_max_impulse": float(j[i].mean()), "tumbles": int(t[i].sum())} for i in per]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir")
    ap.add_argument("--controllers", nargs="+", default=["unplanned", "dp", "policy"])
    ap.add_argument("--settle", nargs="+", default=["stance", "hold", "arms", "legs"])
    ap.add_argument("--arms", nargs="+", default=["forward", "down"])
    ap.add_argument("--last-parts", nargs="*", default=[], help="parts after whose landing nothing more is planned")
    ap.add_argument("--brace", nargs="+", default=["off"], choices=["on", "off"],
                    help="arms extended (on) or at the stance's reference (off) while a hand contact is prepared")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    enable_compilation_cache()
    run = load_run(args.run_dir)
    exp = run.experiment
    scene = exp.body.scene
    n_st = len(exp.spec.stances)
    last = tuple(exp.spec.part_index(p) for p in args.last_parts)
    stance = np.repeat(np.arange(n_st), len(PUSHES))
    rows = []
    for arms in args.arms:
        start = falls.starts(scene, stance, np.tile(PUSHES, n_st))
        start = arms_down(scene, start) if arms == "down" else start
        sims, s0 = falls.push_starts(scene, jax.tree.map(jnp.asarray, start), 0.1)
        variants = [("unplanned", "-", "-")] if "unplanned" in args.controllers else []
        variants += [(c, st, b) for c in args.controllers if c != "unplanned" for st in args.settle for b in args.brace]
        for c, settle, brace in variants:
            kin = dataclasses.replace(exp.body.kin, brace=brace == "on")
            t0 = time.perf_counter()
            if c == "unplanned":
                s, _ = falls.unplanned_falls(scene, sims)
            elif c == "dp":
                (s, _), _ = falls.dp_falls(scene, kin, exp.planner, sims, s0, settle, last)
            else:
                s, _ = falls.policy_falls(scene, kin, exp.net, exp.model, run.params, sims, settle, last)
            row = {"arms": arms, "controller": c, "settle": settle, "brace": brace, "last_parts": args.last_parts,
                   **figures(s, n_st)}
            rows.append(row)
            per = "  ".join(f"{p['mean_max_impulse']:.3f}/{p['tumbles']}" for p in row["per_stance"])
            print(f"arms {arms:7} {c:9} settle {settle:6} brace {brace:3}  mean {row['mean_max_impulse']:.3f} N s  tumbles "
                  f"{row['tumbles']:2d}  head {row['mean_head_peak_g']:5.1f} G  per stance {per}  "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "stances": [s.name for s in exp.spec.stances],
                       "pushes_N": PUSHES.tolist(), "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
