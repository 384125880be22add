"""Scale-out benchmark: DP plans, training iterations and MJX steps on a 1-device mesh and on every device, in one run;
N-seed training against one seed.

    python benchmarks/scale.py [--plans 4096] [--rollouts 1024] [--mjx-batch 4096] [--seeds 8] [--out FILE.json]
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python benchmarks/scale.py ...   # a 2-device CPU mesh

Each workload runs the same code on ``sharding.make_mesh(devices[:1])`` and on
``sharding.make_mesh()`` (all devices); the compile (first call) is timed apart
and the figure is the best of ``--repeats`` further calls. Scaling efficiency is
(throughput on all devices) / (throughput on one). Workloads: ``Planner.plan``
of ``--plans`` N0 states (plans/s); a training iteration with ``--rollouts``
rollouts (the paper's 100 + 100 minibatch updates of 32; iterations/s); pushed
Unplanned falls of ``--mjx-batch`` scenarios for ``--mjx-steps`` steps (steps/s).
Seeds: ``--iterations`` vmapped iterations of ``--seeds`` seeds against one seed
(the paper's K = 10), on all devices. The experiment is ``--preset``'s (default:
the papers' settings; ``fallmace.experiment.build_experiment``), its DP tuples
(5000) seed the buffers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.config import PRESETS, RunConfig
from fallmace.experiment import Experiment, build_experiment
from fallmace.infra import sharding
from fallmace.infra.runtime import enable_compilation_cache
from fallmace.learning import learner
from fallmace.learning.training import dp_tuples, initial_state, iteration_key, seed_keys
from fallmace.model.initial import sample_initial_states


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first call s, best of ``repeats`` further calls s); ``fn`` must block until its result is ready."""
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return first, best


def dp_workload(planner, states, mesh):
    p = dataclasses.replace(planner, mesh=mesh)
    return lambda: p.plan(states)


def train_workload(exp: Experiment, tuples, config, mesh, seeds: int = 0):
    step = learner.make_iteration(exp.net, exp.model, exp.start, config, exp.depth, mesh, seeds=seeds)
    keys = seed_keys(0, max(seeds, 1))
    state = [sharding.replicate(initial_state(exp.net, config, tuples, keys, bool(seeds)), mesh)]
    it = [0]

    def go():
        state[0], m = step(state[0], sharding.replicate_key(iteration_key(keys, it[0], bool(seeds)), mesh))
        it[0] += 1
        jax.block_until_ready(m)

    return go


def mjx_workload(scene, stance, push, steps, mesh):
    from fallmace.body import falls, rollout

    (st, f), _ = sharding.put_batch((stance, push), mesh)
    sims, _ = falls.push_phase(scene, st, f)
    targets = jnp.asarray(scene.stance_ctrl)[st]
    return lambda: jax.block_until_ready(falls.max_window_impulses(scene, rollout.unplanned, sims, targets, steps))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--plans", type=int, default=4096, help="N0 states planned per DP call")
    ap.add_argument("--rollouts", type=int, default=1024, help="K of the timed training iteration")
    ap.add_argument("--mjx-batch", type=int, default=4096)
    ap.add_argument("--mjx-steps", type=int, default=200)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=20, help="iterations of the seed comparison")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip", nargs="*", default=[], choices=["dp", "train", "mjx", "seeds"])
    ap.add_argument("--preset", choices=list(PRESETS), default="paper",
                    help="the experiment (DP resolution, DP tuple count, learner settings); quick: a smoke run")
    ap.add_argument("--cache-dir", default="", help="cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    enable_compilation_cache()
    devices = jax.devices()
    meshes = {1: sharding.make_mesh(devices[:1]), len(devices): sharding.make_mesh(devices)}
    config0 = dataclasses.replace(PRESETS[args.preset][1], run=RunConfig(cache_dir=args.cache_dir))
    exp = build_experiment(config0)
    planner = exp.planner
    report = {"device": devices[0].device_kind, "backend": jax.default_backend(), "devices": len(devices), "rows": []}

    def record(workload, unit, amount, fns):
        for n, fn in fns.items():
            first, best = timed(fn, args.repeats)
            row = {"workload": workload, "devices": n, "first_call_s": first, "best_s": best, f"{unit}_per_s": amount / best}
            report["rows"].append(row)
            print(f"{workload:6} on {n} device(s): {amount / best:12.1f} {unit}/s (first call {first:.1f} s)", flush=True)
        if len(fns) > 1:
            rates = [r[f"{unit}_per_s"] for r in report["rows"][-len(fns):]]
            report[f"{workload}_scaling"] = rates[-1] / rates[0]
            print(f"{workload:6} scaling on {len(devices)} devices: {rates[-1] / rates[0]:.2f}x", flush=True)

    if "dp" not in args.skip:
        states = jax.tree.map(np.asarray, sample_initial_states(exp.start, jax.random.key(5), (args.plans,))[0])
        record("dp", "plans", args.plans, {n: dp_workload(planner, states, m) for n, m in meshes.items()})
    tuples = dp_tuples(exp, config0.seed, config0.n_tuples) if not {"train", "seeds"} <= set(args.skip) else None
    if "train" not in args.skip:
        config = dataclasses.replace(config0.learner, rollouts=args.rollouts)
        record("train", "iterations", 1, {n: train_workload(exp, tuples, config, m) for n, m in meshes.items()})
    if "mjx" not in args.skip:
        scene = exp.body.scene
        rng = np.random.default_rng(0)
        stance = rng.integers(0, len(exp.spec.stances), args.mjx_batch).astype(np.int32)
        push = rng.uniform(1.0, 8.0, args.mjx_batch).astype(np.float32)
        record("mjx", "steps", args.mjx_batch * args.mjx_steps,
               {n: mjx_workload(scene, stance, push, args.mjx_steps, m) for n, m in meshes.items()})
    if "seeds" not in args.skip:
        config = config0.learner
        mesh = meshes[len(devices)]
        rows = {}
        for seeds in (0, args.seeds):
            go = train_workload(exp, tuples, config, mesh, seeds=seeds)
            t0 = time.perf_counter()
            go()
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            for _ in range(args.iterations):
                go()
            per = (time.perf_counter() - t0) / args.iterations
            rows[max(seeds, 1)] = per
            report["rows"].append({"workload": "seeds", "seeds": max(seeds, 1), "first_call_s": first, "s_per_iteration": per})
            print(f"seeds  {max(seeds, 1):3d}: {1e3 * per:.1f} ms per iteration (first call {first:.1f} s)", flush=True)
        report["seeds_throughput_gain"] = args.seeds * rows[1] / rows[args.seeds]
        print(f"{args.seeds} seeds in one vmapped run: {report['seeds_throughput_gain']:.2f}x the seed-iterations/s of one seed")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
