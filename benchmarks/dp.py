"""DP planner benchmark: table building, plan latency and throughput, peak memory, DP quality.

    python benchmarks/dp.py [--out FILE.json] [--n-states 1000] [--resolutions 2015 fine]

At the 2015 resolution (21 rdot x 21 theta2 x every 5 ms, value grid 64 x 61 x 9)
and a finer nested one (41 x 41), each the planner of an experiment with the
papers' settings (``fallmace.experiment.build_experiment``). Quality is over
1000 N0 states drawn with the held-out seed (``paper.TEST_SEED``, 2018: the
final comparison's states, never used in training; ``--seed`` picks another).
Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import tempfile
import time

import jax
import numpy as np

from fallmace import paper
from fallmace.config import DPConfig, RunConfig, TrainConfig
from fallmace.experiment import build_experiment
from fallmace.infra.runtime import enable_compilation_cache
from fallmace.model.initial import fixed_states
from fallmace.planning.planner import load_planner

RESOLUTIONS = {"2015": DPConfig(), "fine": DPConfig(n_rdot=41, n_theta2=41)}


def peak_memory_mb() -> float:
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and "peak_bytes_in_use" in stats:
        return stats["peak_bytes_in_use"] / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # host RSS (KiB on Linux)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="")
    ap.add_argument("--n-states", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=paper.TEST_SEED,
                    help="seed of the N0 states (default: the held-out seed of the final comparison, never used in training)")
    ap.add_argument("--resolutions", nargs="+", default=list(RESOLUTIONS), choices=list(RESOLUTIONS))
    ap.add_argument("--cache-dir", default="")
    ap.add_argument("--batch", type=int, default=0, help="states per search call (default: DPConfig's)")
    args = ap.parse_args()
    enable_compilation_cache()
    rows = []
    states = None
    for name in args.resolutions:
        config = RESOLUTIONS[name]
        if args.batch:
            config = dataclasses.replace(config, batch=args.batch)
        # The experiment at this resolution (the papers' settings otherwise); its planner's tables come from the cache
        # when they are there, else they are built and cached here (compilation included: then that is the cold build,
        # with the kinematic tables' build too if they were not cached either; "tables_from_cache" says which).
        t0 = time.perf_counter()
        exp = build_experiment(TrainConfig(dp=config, run=RunConfig(cache_dir=args.cache_dir)))
        t_experiment = time.perf_counter() - t0
        if states is None:
            states = fixed_states(exp.start, args.seed, args.n_states)
        # Timed rebuilds of the same tables into empty cache directories; the first in this process compiles.
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            load_planner(exp.model, exp.tables, config, tmp, name=exp.spec.name)
            t_first = time.perf_counter() - t0
            t0 = time.perf_counter()
            load_planner(exp.model, exp.tables, config, tmp + "/again", name=exp.spec.name)
            t_tables = time.perf_counter() - t0
        t_tables_cold = t_first if exp.planner.from_cache else t_experiment
        planner = exp.planner
        one = jax.tree.map(lambda x: x[:1], states)
        planner.plan(one)  # compile batch-1 shapes
        lat = []
        for i in range(min(20, len(states.theta1))):
            s = jax.tree.map(lambda x: x[i : i + 1], states)
            t0 = time.perf_counter()
            planner.plan(s)
            lat.append(time.perf_counter() - t0)
        planner.plan(states)  # compile batch shapes
        t0 = time.perf_counter()
        plan = planner.plan(states)
        t_batch = time.perf_counter() - t0
        result = planner.replay(states, plan)
        rows.append({
            "resolution": name, "n_rdot": config.n_rdot, "n_theta2": config.n_theta2,
            "grid": [config.n_theta1, config.n_dtheta1, config.n_r1], "table_method": config.table_method,
            "tables_s": t_tables, "tables_cold_s": t_tables_cold, "plan_batch1_ms": 1e3 * statistics.median(lat),
            "plan_throughput_ms_per_state": 1e3 * t_batch / len(states.theta1), "batch": config.batch,
            "mean_max_impulse": float(np.mean(result.max_impulse)), "mean_reward": float(np.mean(result.min_reward)),
            "n_states": len(states.theta1), "seed": args.seed, "peak_memory_mb": peak_memory_mb(),
            "experiment_s": t_experiment, "tables_from_cache": planner.from_cache,
        })
    report = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "rows": rows}
    print(f"device: {report['device']} ({report['backend']}); {args.n_states} N0 states, seed {args.seed}")
    print(f"{'resolution':>10} {'tables s':>9} {'cold s':>7} {'plan@1 ms':>10} "
          f"{'ms/state@B':>11} {'mean j':>7} {'mean r':>7} {'peak MB':>8}")
    for r in rows:
        print(f"{r['resolution']:>10} {r['tables_s']:9.1f} {r['tables_cold_s']:7.1f} {r['plan_batch1_ms']:10.1f} "
              f"{r['plan_throughput_ms_per_state']:11.2f} {r['mean_max_impulse']:7.4f} {r['mean_reward']:7.4f} "
              f"{r['peak_memory_mb']:8.0f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
