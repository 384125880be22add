"""The simulator's cost and what it changes: MJX's JAX and Warp backends side by side, and the physics options.

    python benchmarks/physics.py [--robots bioloidgp op3] [--impls jax warp] [--batches 1024 8192] [--steps 500]
        [--metrics-falls 1000] [--variants jax:0.001 warp:0.001 jax:0.002 warp:0.002] [--out FILE.json]

Throughput (per robot, simulator and batch; ``--impls`` as the variants, e.g. ``jax
warp jax:0.002 jax:0.001:2``): pushed Unplanned falls (the scene, the
floor-force readout and the impulse metric at every step; ``falls.max_window_impulses``),
``--steps`` physics steps in one jitted ``lax.scan`` vmapped over the batch, after
the push phase; timed twice, the first call compiling (``compile_s`` is the
difference).

Metrics (``--metrics-falls N``, BioloidGP): one batch of the sweep (every stance x
pushes of 1..8 N for 0.1 s), the 2017 cases and N randomised falls
(``falls.random_starts``, seed 2018, the evaluation's set), all Unplanned, each
start's pose held until the longest push ends; for each variant (backend:time
step[:iterations], the backend ``jax/mjx`` for JAX with MJX's own step, ``PhysicsConfig.mujoco_implicit`` off)
the mean max impulse, head peak and tumbles, each fall's figures against the first
variant's and against CPU MuJoCo (float64, the first ``--cpu-falls`` falls) and the wall
time of the whole batch after its compile.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from fallmace import paper
from fallmace.body import falls, reference, rollout
from fallmace.body.scene import make_scene
from fallmace.config import PhysicsConfig, RandomFallsConfig
from fallmace.evaluation.full_body_report import robot_cases, sweep_pushes
from fallmace.infra.runtime import prepare_mjx_process
from fallmace.model.robot import load_robot


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def throughput(robot: str, variant: str, batches: list[int], steps: int) -> list[dict]:
    """Physics steps per second of pushed Unplanned falls of ``robot`` on ``variant`` (``parse_variant``) at each batch
    size, and the simulated seconds per second."""
    spec = load_robot(robot)
    scene = make_scene(spec, dataclasses.replace(parse_variant(variant), max_worlds=max(batches)))
    rng = np.random.default_rng(0)
    rows = []
    for b in batches:
        stance = jnp.asarray(rng.integers(0, len(spec.stances), b).astype(np.int32))
        push = jnp.asarray(rng.uniform(1.0, 8.0, b).astype(np.float32) * spec.push_scale)
        t0 = time.perf_counter()
        sims, _ = jax.block_until_ready(falls.push_phase(scene, stance, push))
        push_s = time.perf_counter() - t0
        targets = jax.device_put(jnp.asarray(scene.stance_ctrl)[stance])
        fn = lambda s, t: falls.max_window_impulses(scene, rollout.unplanned, s, t, steps)  # noqa: E731
        _, first = _timed(fn, sims, targets)
        _, again = _timed(fn, sims, targets)
        row = {"robot": robot, "variant": variant, "physics": dataclasses.asdict(scene.physics), "batch": b,
               "steps": steps, "first_call_s": first, "compile_s": first - again, "run_s": again,
               "steps_per_s": b * steps / again, "simulated_s_per_s": b * steps * scene.dt / again,
               "push_phase_s_with_compile": push_s}
        print(f"{robot:10s} {variant:12s} batch {b:6d}: {row['steps_per_s']:12,.0f} physics steps/s "
              f"(compile {row['compile_s']:.1f} s; push phase {push_s:.1f} s with its compile)", flush=True)
        rows.append(row)
    return rows


def metric_starts(scene, n_random: int, seed: int) -> tuple[falls.Starts, dict]:
    """The sweep, the 2017 cases and ``n_random`` randomised starts in one ``Starts`` batch, and where each lies."""
    spec = scene.spec
    pushes = sweep_pushes(spec, ())
    stance = np.repeat(np.arange(len(spec.stances)), len(pushes))
    push = np.tile(np.asarray(pushes, np.float32), len(spec.stances))
    cases = robot_cases(spec)
    stance = np.concatenate([stance, [spec.stance_index(s) for s, _ in cases]]).astype(np.int32)
    push = np.concatenate([push, [f for _, f in cases]]).astype(np.float32)
    plain = falls.starts(scene, stance, push)
    parts = [plain]
    if n_random:
        parts.append(jax.tree.map(np.asarray, falls.random_starts(scene, jax.random.PRNGKey(seed), n_random,
                                                                  RandomFallsConfig())))
    start = jax.tree.map(lambda *x: np.concatenate(x), *parts)
    n_sweep = len(pushes) * len(spec.stances)
    return start, {"sweep": slice(0, n_sweep), "cases_2017": slice(n_sweep, n_sweep + len(cases)),
                   "random": slice(n_sweep + len(cases), n_sweep + len(cases) + n_random)}


def parse_variant(text: str) -> PhysicsConfig:
    """``backend[:time step[:iterations]]`` -> ``PhysicsConfig``; the backend ``jax/mjx`` is JAX with MJX's own step
    (``mujoco_implicit`` off, the simulator of the runs made before 2026-12-24), ``jax`` and ``jax/mujoco`` JAX with
    MuJoCo's step (the default)."""
    parts = text.split(":")
    impl, dt = parts[0], float(parts[1]) if len(parts) > 1 else 0.0
    it = int(parts[2]) if len(parts) > 2 else 0
    return PhysicsConfig(impl=impl.split("/")[0], timestep=dt, iterations=it, mujoco_implicit=impl != "jax/mjx")


def metrics(robot: str, variants: list[str], n_random: int, cpu_falls: int) -> dict:
    """Each variant's Unplanned falls on the same starts: their figures, against the first variant's and CPU MuJoCo."""
    spec = load_robot(robot)
    hold_s = RandomFallsConfig().push_s_max
    out, first = {"variants": {}}, None
    ref_cpu = None
    start, where = metric_starts(make_scene(spec), n_random, paper.TEST_SEED)  # the same starts for every variant
    n = len(start.stance)
    dev = jax.tree.map(jnp.asarray, start)
    for v in variants:
        scene = make_scene(spec, dataclasses.replace(parse_variant(v), max_worlds=n))

        def run(scene=scene):
            sims, _ = falls.push_starts(scene, dev, hold_s)
            summary, _ = falls.unplanned_falls(scene, sims)
            return summary

        summary, first_s = _timed(run)
        summary, wall = _timed(run)
        s = jax.tree.map(np.asarray, summary)
        figures = {"impulse": s.max_window_impulse, "head_g": s.peak_accel_g, "tumbled": s.tumbled}
        if ref_cpu is None and cpu_falls:
            k = min(cpu_falls, n)
            ref_cpu = [reference.cpu_fall(scene, int(start.stance[i]), float(start.push[i]), float(start.push_s[i]),
                                          falls.DURATION_S, start.qpos[i], start.ctrl[i], start.push_offset[i])
                       for i in range(k)]
        row = {"physics": dataclasses.asdict(scene.physics), "falls": n, "first_call_s": first_s, "wall_s": wall}
        for name, sl in where.items():
            if sl.stop <= sl.start:
                continue
            row[name] = {"mean_max_impulse": float(figures["impulse"][sl].mean()),
                         "mean_head_peak_g": float(figures["head_g"][sl].mean()),
                         "tumbles": int(figures["tumbled"][sl].sum()), "n": sl.stop - sl.start}
            if first is not None:
                rel = np.abs(figures["impulse"][sl] - first["impulse"][sl]) / np.maximum(first["impulse"][sl], 1e-6)
                relg = np.abs(figures["head_g"][sl] - first["head_g"][sl]) / np.maximum(first["head_g"][sl], 1e-6)
                row[name] |= {"vs_first_mean_impulse_ratio": float(figures["impulse"][sl].mean() / first["impulse"][sl].mean()),
                              "vs_first_median_rel_impulse": float(np.median(rel)),
                              "vs_first_mean_head_ratio": float(figures["head_g"][sl].mean() / first["head_g"][sl].mean()),
                              "vs_first_median_rel_head": float(np.median(relg)),
                              "vs_first_tumbles_differ": int((figures["tumbled"][sl] != first["tumbled"][sl]).sum())}
        if ref_cpu:
            k = len(ref_cpu)
            cpu_j = np.asarray([r["max_window_impulse"] for r in ref_cpu])
            cpu_g = np.asarray([r["peak_accel_g"] for r in ref_cpu])
            row["vs_cpu_mujoco"] = {"falls": k,
                                    "median_rel_impulse": float(np.median(np.abs(figures["impulse"][:k] - cpu_j) / cpu_j)),
                                    "mean_impulse_ratio": float(figures["impulse"][:k].mean() / cpu_j.mean()),
                                    "median_rel_head": float(np.median(np.abs(figures["head_g"][:k] - cpu_g) / cpu_g))}
        print(f"{robot} {v:14s}: {n} falls in {wall:.2f} s (first call {first_s:.1f} s); "
              + "; ".join(f"{k} {row[k]['mean_max_impulse']:.4f} N s, {row[k]['mean_head_peak_g']:.1f} G, "
                          f"{row[k]['tumbles']} tumbles" for k in where if k in row)
              + (f"; vs CPU MuJoCo median {row['vs_cpu_mujoco']['median_rel_impulse']:.2%}" if ref_cpu else ""),
              flush=True)
        out["variants"][v] = row
        if first is None:
            first = figures
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", nargs="+", default=["bioloidgp"])
    ap.add_argument("--impls", nargs="*", default=["jax"],
                    help="the throughput rows' simulators: backend[:time step[:solver iterations]] (jax, warp:0.002, ...)")
    ap.add_argument("--batches", type=int, nargs="+", default=[64])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--metrics-falls", type=int, default=-1, help="randomised falls of the metrics batch (-1: no metrics)")
    ap.add_argument("--variants", nargs="+", default=["jax:0.001", "warp:0.001", "jax:0.002", "warp:0.002"],
                    help="backend:time step[:solver iterations] of the metrics rows (the first is the reference)")
    ap.add_argument("--cpu-falls", type=int, default=20, help="falls of the metrics batch run in CPU MuJoCo too")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    report = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "throughput": []}

    def save():
        if args.out:
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2, default=float)

    if args.metrics_falls >= 0:
        report["metrics"] = metrics(args.robots[0], args.variants, args.metrics_falls, args.cpu_falls)
        save()
    for robot in args.robots:
        for impl in args.impls:
            report["throughput"] += throughput(robot, impl, args.batches, args.steps)
            save()


if __name__ == "__main__":
    main()
