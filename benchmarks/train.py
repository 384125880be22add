"""Training benchmark: wall-clock of the MACE iterations, compile time apart; numpy policy latency.

    python benchmarks/train.py [--iterations 1000] [--rollouts 10 1024] [--scaled-iterations 100] [--out FILE.json]

The replay buffer is seeded with 5000 DP tuples (default DP resolution, cached
tables); their generation is not timed here. The first iteration's time is the
compile time; the rest is the training wall-clock. The deployment latency is
the median of single-state queries of the numpy policy exported from the run.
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

from fallmace.planning import dp
from fallmace.learning import learner
from fallmace.learning import mace
from fallmace.model.abstract import make_model
from fallmace.learning.checkpoint import export_policy
from fallmace.config import DPConfig, LearnerConfig, ModelConfig
from fallmace.deploy.policy import Policy
from fallmace.model.feasibility import load_tables
from fallmace.model.initial import make_start_distribution
from fallmace.planning.planner import load_planner
from fallmace.model.robot import load_robot
from fallmace.infra.runtime import enable_compilation_cache
from fallmace.learning.training import Run, dp_tuples


def time_training(run, net, tuples, config: LearnerConfig, seed: int = 0) -> dict:
    depth = dp.longest_path(run.spec.successors) + 1
    state = learner.init_state(net, config, jax.random.key(seed), tuples)
    step = learner.make_iteration(net, run.model, run.start, config, depth)
    key = jax.random.key(seed)
    t0 = time.perf_counter()
    state, m = step(state, jax.random.fold_in(key, 0))
    jax.block_until_ready(state)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for it in range(1, config.iterations):
        state, m = step(state, jax.random.fold_in(key, it))
    jax.block_until_ready(state)
    train_s = time.perf_counter() - t0
    return {"rollouts": config.rollouts, "iterations": config.iterations, "first_iteration_s": compile_s,
            "train_s": train_s, "s_per_iteration": train_s / max(config.iterations - 1, 1), "params": state.params}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iterations", type=int, default=1000)
    ap.add_argument("--rollouts", type=int, nargs="+", default=[10])
    ap.add_argument("--scaled-iterations", type=int, default=100, help="iterations of runs with more than 10 rollouts")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    enable_compilation_cache()
    spec = load_robot("bioloidgp")
    kin = load_tables(spec)
    model = make_model(spec, kin)
    planner = load_planner(model, spec.successors, kin, ModelConfig(), DPConfig(), name=spec.name)
    run = Run(spec=spec, model=model, start=make_start_distribution(spec), planner=planner)
    tuples = dp_tuples(run, 0, 5000)
    net = mace.make_mace(model, spec.n_experts)
    rows = []
    for k in args.rollouts:
        its = args.iterations if k <= 10 else args.scaled_iterations
        r = time_training(run, net, tuples, dataclasses.replace(LearnerConfig(), rollouts=k, iterations=its))
        params = r.pop("params")
        rows.append(r)
        print(f"K={k:5d}: {its} iterations in {r['train_s']:.1f} s ({1e3 * r['s_per_iteration']:.1f} ms/iteration), "
              f"first iteration (compile) {r['first_iteration_s']:.1f} s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        export_policy(f"{tmp}/policy.npz", jax.tree.map(np.asarray, params), spec, model, net)
        policy = Policy.load(f"{tmp}/policy.npz")
    lat = []
    for i in range(1000):
        t0 = time.perf_counter()
        policy(i % 9, 0.1, 2.0, 0.18, 0.0)
        lat.append(time.perf_counter() - t0)
    latency_ms = 1e3 * statistics.median(lat)
    print(f"numpy policy, batch 1: {latency_ms:.3f} ms per query (paper: 0.8 ms)")
    report = {"device": jax.devices()[0].device_kind, "rows": rows, "policy_query_ms": latency_ms}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
