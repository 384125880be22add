"""Training benchmark: wall-clock of the MACE iterations, compile time apart; numpy policy latency.

    python benchmarks/train.py [--iterations 1000] [--rollouts 10 1024] [--scaled-iterations 100] [--jit-units]
        [--unroll 1 8 25] [--profile DIR] [--out FILE.json]

The experiment is ``--preset``'s (default: the papers' settings, built by
``fallmace.experiment.build_experiment``); the replay buffer is seeded with its
DP tuples (5000, default DP resolution, cached tables); their generation is not
timed here. The first iteration's time is the compile time; the rest is the
training wall-clock. The deployment latency is the median of single-state
queries of the numpy policy exported from the last timed run, one query per
state of ``--query-states`` N0 states drawn with a fixed seed (the held-out
seed 2018 by default).

``--unroll``: the rows again for each free-phase unroll (``FallModel.unroll``, integrator steps per iteration of
the free phase's loop; the same numbers, fewer loop iterations). ``--profile DIR``: a few iterations of the first
row's setting under ``jax.profiler`` (a Perfetto trace in DIR), summarised by ``benchmarks/trace_summary.py``:
where a device's time goes, kernel by kernel.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time

import jax
import numpy as np

from fallmace import paper
from fallmace.config import PRESETS, LearnerConfig, RunConfig
from fallmace.deploy.policy import Policy
from fallmace.experiment import Experiment, build_experiment
from fallmace.infra import sharding
from fallmace.infra.runtime import enable_compilation_cache, enable_gpu_command_buffers
from fallmace.learning import learner
from fallmace.learning.checkpoint import export_policy
from fallmace.learning.training import dp_tuples
from fallmace.model.initial import fixed_states


def time_training(exp: Experiment, tuples, config: LearnerConfig, seed: int = 0, unroll: bool = False, chunk: int = 0,
                  model=None, profile_dir: str = "") -> dict:
    """The iterations as ``training.train`` runs them: the state and each key placed on the global mesh first (an
    unplaced initial state would compile the step a second time, inside the timed iterations), the metrics read back
    after each call (the host loop's sync). ``unroll``: the rollout's contacts unrolled or scanned; ``chunk`` > 0:
    that many iterations scanned in one jitted call (the first call, compile included, is one chunk). ``model``: the
    abstract model (default ``exp.model``). ``profile_dir``: after the timing, five more calls under ``jax.profiler``
    into that directory."""
    mesh = sharding.global_mesh()
    model = exp.model if model is None else model
    state = sharding.replicate(learner.init_state(exp.net, config, jax.random.key(seed), tuples), mesh)
    step = learner.make_iteration(exp.net, model, exp.start, config, exp.depth, mesh, chunk=chunk, unroll=unroll)
    key = jax.random.key(seed)
    per_call = max(chunk, 1)
    keys = lambda it: (jax.numpy.stack([jax.random.fold_in(key, it + j) for j in range(chunk)]) if chunk  # noqa: E731
                       else jax.random.fold_in(key, it))
    t0 = time.perf_counter()
    state, m = step(state, sharding.replicate_key(keys(0), mesh))
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    calls = max(config.iterations // per_call - 1, 1)
    t0 = time.perf_counter()
    for c in range(1, calls + 1):
        state, m = step(state, sharding.replicate_key(keys(c * per_call), mesh))
        float(np.mean(m["temperature"]))  # the host loop reads its metrics every call
    jax.block_until_ready(state)
    train_s = time.perf_counter() - t0
    if profile_dir:
        with jax.profiler.trace(profile_dir, create_perfetto_trace=True):
            for c in range(calls + 1, calls + 6):
                state, m = step(state, sharding.replicate_key(keys(c * per_call), mesh))
                float(np.mean(m["temperature"]))
            jax.block_until_ready(state)
    return {"rollouts": config.rollouts, "iterations": (calls + 1) * per_call, "unroll": unroll, "chunk": chunk,
            "free_phase_unroll": model.unroll,
            "first_iteration_s": compile_s, "train_s": train_s, "s_per_iteration": train_s / (calls * per_call),
            "params": state.params}


def policy_latency_ms(exp: Experiment, params, n: int, seed: int) -> float:
    """Median wall time (ms) of one numpy-policy query, over ``n`` states of N0 drawn with ``seed``, one per query."""
    with tempfile.TemporaryDirectory() as tmp:
        export_policy(f"{tmp}/policy.npz", jax.tree.map(np.asarray, params), exp.spec, exp.model, exp.net)
        policy = Policy.load(f"{tmp}/policy.npz")
    s = fixed_states(exp.start, seed, n)
    rows = [tuple(x.item() for x in row) for row in zip(s.c1, s.theta1, s.dtheta1, s.r1, s.dr1, s.t, strict=True)]
    policy(*rows[0])  # first call outside the timing
    lat = []
    for row in rows:
        t0 = time.perf_counter()
        policy(*row)
        lat.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(lat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--rollouts", type=int, nargs="+", default=[10])
    ap.add_argument("--scaled-iterations", type=int, default=100, help="iterations of runs with more than 10 rollouts")
    ap.add_argument("--preset", choices=list(PRESETS), default="paper",
                    help="the experiment (DP resolution, DP tuple count, learner settings); quick: a smoke run")
    ap.add_argument("--query-states", type=int, default=1000, help="N0 states of the numpy policy's latency")
    ap.add_argument("--query-seed", type=int, default=paper.TEST_SEED, help="seed of those states (default: the held-out seed)")
    ap.add_argument("--cache-dir", default="", help="cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)")
    ap.add_argument("--jit-units", action="store_true",
                    help="also time the contact rollout as a scan and 10 iterations per jitted call (both ways), K = 10")
    ap.add_argument("--unroll", type=int, nargs="+", default=[1],
                    help="free-phase unrolls (FallModel.unroll) of the rollouts rows, each timed")
    ap.add_argument("--profile", default="", help="directory of a jax.profiler trace of 5 iterations (first row)")
    ap.add_argument("--no-command-buffers", action="store_true",
                    help="leave XLA's GPU while loops unrecorded (runtime.GPU_COMMAND_BUFFERS off: the earlier launch)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if not args.no_command_buffers:
        enable_gpu_command_buffers()
    enable_compilation_cache()
    config = dataclasses.replace(PRESETS[args.preset][1], run=RunConfig(cache_dir=args.cache_dir))
    exp = build_experiment(config)
    tuples = dp_tuples(exp, config.seed, config.n_tuples)
    rows = []
    for u in args.unroll:
        for k in args.rollouts:
            its = args.iterations if k <= 10 else args.scaled_iterations
            r = time_training(exp, tuples, dataclasses.replace(config.learner, rollouts=k, iterations=its),
                              model=exp.model.replace(unroll=u), profile_dir=args.profile if not rows else "")
            params = r.pop("params")
            rows.append(r)
            print(f"K={k:5d}, free-phase unroll {u:3d}: {its} iterations in {r['train_s']:.1f} s "
                  f"({1e3 * r['s_per_iteration']:.1f} ms/iteration), first iteration (compile) "
                  f"{r['first_iteration_s']:.1f} s", flush=True)
    if args.profile:
        from trace_summary import summarise  # benchmarks/trace_summary.py, beside this file

        print(summarise(args.profile, iterations=5))
    if args.jit_units:
        for unroll, chunk in ((True, 0), (False, 0), (True, 10), (False, 10)):
            r = time_training(exp, tuples, dataclasses.replace(config.learner, rollouts=10, iterations=args.scaled_iterations),
                              unroll=unroll, chunk=chunk)
            r.pop("params")
            rows.append(r)
            print(f"K=   10, contacts {'unrolled' if unroll else 'scanned '}, {chunk or 1:2d} iteration(s) per call: "
                  f"{1e3 * r['s_per_iteration']:.1f} ms/iteration, first call (compile) {r['first_iteration_s']:.1f} s",
                  flush=True)
    latency_ms = policy_latency_ms(exp, params, args.query_states, args.query_seed)
    print(f"numpy policy, batch 1: {latency_ms:.3f} ms per query, median of {args.query_states} N0 states "
          f"(seed {args.query_seed}; paper: 0.8 ms)")
    report = {"device": jax.devices()[0].device_kind, "preset": args.preset, "n_tuples": config.n_tuples, "rows": rows,
              "policy_query_ms": latency_ms, "policy_query_states": args.query_states, "policy_query_seed": args.query_seed}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
