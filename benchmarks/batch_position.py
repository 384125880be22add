"""How far does a batched fall move with its row in the batch? The same falls, in order and with the rows rolled.

    python benchmarks/batch_position.py [--sets sweep random] [--n-random 48] [--shifts 1 5 11]
                                        [--controllers unplanned reflex] [--out FILE.json]

Each set of pushed falls (``sweep``: the three stances x 1-8 N; ``random``: the
randomised forward set of ``eval.py --random-falls``, seed 2018) runs as one
batch under each controller (Unplanned; the robot folder's shipped reflex), from
the push on, and again with its rows rolled by each shift, so that every fall sits
at another row of a batch of the same shape (the same compiled program). Per
fall the rolled run is compared with the run in order: the max 20 ms impulse, the
head's peak acceleration, the tumble flag. A row's arithmetic should not depend on
where it sits, yet XLA's vectorised loops handle rows by position (full SIMD blocks
or the remainder), differently per CPU, and a fall amplifies a rounding difference
(docs/reflex.md, "Batch position"). Prints, per set and controller, the largest and
mean per-fall differences and the change of the set's mean: what any comparison of
controllers or candidates measured in one batch must tolerate
(``config.BATCH_POSITION_RTOL``).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from fallmace.body import falls, ik, reflex
from fallmace.body.scene import make_scene
from fallmace.config import RandomFallsConfig
from fallmace.model.robot import load_robot

RANDOM_SEED = 2018
"""The randomised set's seed (``eval.py --random-falls``'s default)."""


def fall_set(scene, name: str, n_random: int) -> falls.Starts:
    if name == "sweep":
        stance = np.repeat(np.arange(len(scene.spec.stances)), 8).astype(np.int32)
        push = np.tile(np.arange(1.0, 9.0), len(scene.spec.stances)) * scene.spec.push_scale
        return falls.starts(scene, stance, push)
    if name == "random":
        return jax.tree.map(np.asarray, falls.random_starts(scene, jax.random.PRNGKey(RANDOM_SEED), n_random,
                                                            RandomFallsConfig()))
    raise SystemExit(f"batch_position.py: unknown set {name!r} (sweep, random)")


def run(scene, kin, table, controller: str, start: falls.Starts, duration_s: float) -> dict[str, np.ndarray]:
    hold = float(np.max(start.push_s))
    sims, _ = falls.push_starts(scene, start, hold)
    if controller == "unplanned":
        summary, _ = falls.unplanned_falls(scene, sims, duration_s=duration_s)
    else:
        summary, _ = reflex.reflex_falls(scene, kin, table, sims, np.asarray(start.stance), duration_s=duration_s)
    return {"max_impulse": np.asarray(summary.max_window_impulse, np.float64),
            "head_peak_g": np.asarray(summary.peak_accel_g, np.float64), "tumbled": np.asarray(summary.tumbled)}


def compare(base: dict, rolled: dict) -> dict:
    d = np.abs(rolled["max_impulse"] - base["max_impulse"])
    rel = d / np.maximum(base["max_impulse"], 1e-9)
    head = np.abs(rolled["head_peak_g"] - base["head_peak_g"]) / np.maximum(base["head_peak_g"], 1e-9)
    mean_rel = abs(rolled["max_impulse"].mean() - base["max_impulse"].mean()) / base["max_impulse"].mean()
    return {"falls_changed": int((d > 0).sum()), "max_abs_Ns": float(d.max()), "max_rel": float(rel.max()),
            "mean_rel": float(rel.mean()), "head_peak_max_rel": float(head.max()),
            "tumble_flips": int((rolled["tumbled"] != base["tumbled"]).sum()), "set_mean_rel": float(mean_rel)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="bioloidgp")
    ap.add_argument("--sets", nargs="+", default=["sweep", "random"])
    ap.add_argument("--n-random", type=int, default=48)
    ap.add_argument("--shifts", nargs="+", type=int, default=[1, 5, 11])
    ap.add_argument("--controllers", nargs="+", default=["unplanned", "reflex"])
    ap.add_argument("--duration-s", type=float, default=falls.DURATION_S)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    from fallmace.infra.runtime import prepare_mjx_process

    prepare_mjx_process()
    scene = make_scene(load_robot(args.robot))
    kin = ik.make_kinematics(scene)
    table = reflex.load(scene.spec.folder / reflex.REFLEX_FILE, scene)[0] if "reflex" in args.controllers else None
    rows = []
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()})")
    print("| set | controller | shift | falls changed | max abs (N s) | max rel | mean rel | head peak max rel "
          "| tumble flips | set mean rel |\n|---|---|---|---|---|---|---|---|---|---|")
    for name in args.sets:
        start = fall_set(scene, name, args.n_random)
        n = len(start.stance)
        for controller in args.controllers:
            t0 = time.perf_counter()
            base = run(scene, kin, table, controller, start, args.duration_s)
            for shift in args.shifts:
                order = np.roll(np.arange(n), shift)  # row i holds fall order[i]
                got = run(scene, kin, table, controller, jax.tree.map(lambda x: x[order], start), args.duration_s)
                back = {k: v[np.argsort(order)] for k, v in got.items()}  # fall order again
                r = {"set": name, "n": n, "controller": controller, "shift": shift, **compare(base, back)}
                rows.append(r)
                print(f"| {name} ({n}) | {controller} | {shift} | {r['falls_changed']} | {r['max_abs_Ns']:.2e} | "
                      f"{r['max_rel']:.2e} | {r['mean_rel']:.2e} | {r['head_peak_max_rel']:.2e} | {r['tumble_flips']} "
                      f"| {r['set_mean_rel']:.2e} |", flush=True)
            print(f"  ({name}, {controller}: {time.perf_counter() - t0:.0f} s)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
