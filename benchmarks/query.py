"""Deployed query benchmark: what a robot sees when it asks the policy for the next contact.

    python benchmarks/query.py RUN_DIR [--states 1000] [--dp-states 200] [--batch 1024] [--baseline REV] [--out F.json]

State sets (``RUN_DIR``'s robot and model): for each stance, ``--states`` N0
states of that stance (the held-out seed 2018; the first query of a fall, at
the stance's pivot), and ``--states`` states at the later contacts of the
policy's own falls from them (the queries a robot makes after each landing:
other pivots, t > 0).

Batch 1, one state per call, each state timed ``--repeats`` times (its median
is its latency; the host is shared, so each figure is also the median of
rounds): the numpy ``Policy`` (``fallmace.deploy``: the input check included)
without and with the action filter, and their difference per state (the
filter); the jitted JAX policy (``mace.act``: network, selection, filter and
fallback; the state sent from the host and the answer read back) and the DP's
first-level search (tables built), on ``--dp-states`` of each set. Batched:
``--batch`` states of all sets in one call, states per second.

``--baseline REV`` also times the numpy ``Policy`` of git revision ``REV``
(its ``fallmace/deploy`` files, loaded beside this one), interleaved state by
state with the current one so that the host's drift hits both alike, and checks
that the two give the same parts and actions.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from fallmace import paper
from fallmace.deploy.policy import Policy
from fallmace.experiment import POLICY_FILE, load_run
from fallmace.infra.runtime import enable_compilation_cache, enable_gpu_command_buffers
from fallmace.learning import learner, mace
from fallmace.model.abstract import FallState
from fallmace.model.initial import sample_initial_states
from fallmace.planning import dp

FIELDS = ("c1", "theta1", "dtheta1", "r1", "dr1", "t")


def state_sets(run, n: int, seed: int) -> dict[str, FallState]:
    """{stance name: n N0 states of that stance, "later contacts": n states at the policy's later contacts}, numpy."""
    exp = run.experiment
    n_stances = len(exp.spec.stances)
    draws = max(4 * n * n_stances, 4096)
    s, stance = sample_initial_states(exp.start, jax.random.key(seed), (draws,))
    s, stance = jax.tree.map(np.asarray, s), np.asarray(stance)
    sets = {}
    for i, st in enumerate(exp.spec.stances):
        idx = np.nonzero(stance == i)[0][:n]
        sets[st.name] = jax.tree.map(lambda x: x[idx], s)
    first = jax.tree.map(lambda *x: np.concatenate(x), *sets.values())
    falls = learner.greedy_falls(exp.net, exp.model, run.params, jax.tree.map(jnp.asarray, first), exp.depth)
    states = jax.tree.map(np.asarray, falls.fall.states)
    k, b = np.nonzero(np.asarray(falls.fall.taken)[1:])
    sets["later contacts"] = jax.tree.map(lambda x: x[k + 1, b][:n], states)
    return sets


def rows_of(s: FallState) -> list[tuple]:
    """One (c1 int, five floats) tuple per state: a robot's query arguments as Python numbers."""
    cols = [np.asarray(getattr(s, f)) for f in FIELDS]
    return [(int(c), *(float(x[i]) for x in cols[1:])) for i, c in enumerate(cols[0])]


def stats_ms(seconds) -> dict:
    a = 1e3 * np.asarray(seconds)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "max": float(np.max(a)), "n": len(a)}


def per_state_latency(fns: dict, rows: list[tuple], repeats: int) -> dict[str, np.ndarray]:
    """{name: (len(rows),) seconds}: each state's median over ``repeats`` calls of each fn, the fns interleaved."""
    for fn in fns.values():
        fn(rows[0])  # first call outside the timing
    out = {name: np.empty(len(rows)) for name in fns}
    for i, row in enumerate(rows):
        times = {name: [] for name in fns}
        for _ in range(repeats):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                fn(row)
                times[name].append(time.perf_counter() - t0)
        for name in fns:
            out[name][i] = statistics.median(times[name])
    return out


def load_baseline(rev: str, policy_path: pathlib.Path):
    """The numpy ``Policy`` of git revision ``rev``, loaded from its ``fallmace/deploy`` files as a separate package."""
    root = pathlib.Path(tempfile.mkdtemp()) / "baseline_deploy"
    root.mkdir()
    names = subprocess.run(["git", "ls-tree", "--name-only", f"{rev}:fallmace/deploy"], check=True, capture_output=True,
                           text=True).stdout.split()
    for name in names:
        text = subprocess.run(["git", "show", f"{rev}:fallmace/deploy/{name}"], check=True, capture_output=True,
                              text=True).stdout
        (root / name).write_text(text.replace("fallmace.deploy", "baseline_deploy"))
    spec = importlib.util.spec_from_file_location("baseline_deploy", root / "__init__.py", submodule_search_locations=[str(root)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["baseline_deploy"] = module
    spec.loader.exec_module(module)
    return module.Policy.load(policy_path)


def numpy_rows(policy, baseline, rows, repeats: int) -> dict:
    fns = {"network": lambda r: policy(*r, apply_filter=False), "both": lambda r: policy(*r)}
    if baseline is not None:
        fns |= {"baseline network": lambda r: baseline(*r, apply_filter=False), "baseline both": lambda r: baseline(*r)}
    lat = per_state_latency(fns, rows, repeats)
    out = {name: stats_ms(v) for name, v in lat.items()}
    out["filter"] = stats_ms(lat["both"] - lat["network"])
    if baseline is not None:
        out["baseline filter"] = stats_ms(lat["baseline both"] - lat["baseline network"])
        new = [policy(*r) for r in rows]
        old = [baseline(*r) for r in rows]
        out["baseline parts differ"] = int(sum(int(a[0]) != int(b[0]) for a, b in zip(new, old)))
        out["baseline max action difference"] = float(max(np.abs(a[1] - b[1]).max() for a, b in zip(new, old)))
    return out


def jax_rows(run, rows, repeats: int, unrolls: list[int]) -> dict:
    """The jitted JAX policy (for each free-phase unroll, ``FallModel.unroll``) and the DP's first-level search at
    batch 1; the state goes from the host and the answer back."""
    exp = run.experiment
    planner = exp.planner
    search = jax.jit(lambda x: dp.search(planner.model, planner.tables, x, planner.succ_lists[x.c1], planner.config))

    def one(row):
        c1, *rest = row
        return FallState(np.asarray([c1], np.int32), *(np.asarray([x], np.float32) for x in rest))

    def policy(unroll):
        model = exp.model.replace(unroll=unroll)
        act = jax.jit(lambda p, x: mace.act(exp.net, model, p, x)[:2])
        return lambda r: jax.device_get(act(run.params, one(r)))

    fns = {("jax policy" if u == 1 else f"jax policy unroll {u}"): policy(u) for u in unrolls}
    fns["dp"] = lambda r: jax.device_get(search(one(r)))
    lat = per_state_latency(fns, rows, repeats)
    return {name: stats_ms(v) for name, v in lat.items()}


def batched(run, policy, states: FallState, repeats: int, baseline=None, unrolls=(1,)) -> dict:
    """States per second of one call on the whole batch: numpy ``Policy`` (and the baseline's), JAX policy (for each
    free-phase unroll), DP search."""
    exp = run.experiment
    planner = exp.planner
    search = jax.jit(lambda x: dp.search(planner.model, planner.tables, x, planner.succ_lists[x.c1], planner.config))
    host = [np.asarray(getattr(states, f)) for f in FIELDS]
    dev = jax.tree.map(jnp.asarray, states)

    def jax_policy(unroll):
        model = exp.model.replace(unroll=unroll)
        act = jax.jit(lambda p, x: mace.act(exp.net, model, p, x)[:2])
        return lambda: jax.block_until_ready(act(run.params, dev))

    fns = {"numpy policy": lambda: policy(*host)}
    fns |= {("jax policy" if u == 1 else f"jax policy unroll {u}"): jax_policy(u) for u in unrolls}
    fns["dp"] = lambda: jax.block_until_ready(search(dev))
    if baseline is not None:
        fns["baseline numpy policy"] = lambda: baseline(*host)
    out = {}
    for name, fn in fns.items():
        fn()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        s = statistics.median(times)
        out[name] = {"call_ms": 1e3 * s, "states_per_s": len(host[0]) / s}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", nargs="?", default="runs/paper", help="a finished run (train.py's output)")
    ap.add_argument("--states", type=int, default=1000, help="states per set (each stance's N0, later contacts)")
    ap.add_argument("--dp-states", type=int, default=200, help="states per set for the JAX policy and the DP at batch 1")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per state (their median is its latency)")
    ap.add_argument("--batch", type=int, default=1024, help="states of the batched call")
    ap.add_argument("--seed", type=int, default=paper.TEST_SEED, help="seed of the N0 draws (default: held-out 2018)")
    ap.add_argument("--baseline", default="", help="git revision whose numpy Policy is timed beside this one")
    ap.add_argument("--no-jax", action="store_true", help="numpy Policy only")
    ap.add_argument("--unroll", type=int, nargs="+", default=[1], help="free-phase unrolls of the JAX policy to time")
    ap.add_argument("--no-command-buffers", action="store_true",
                    help="leave XLA's GPU while loops unrecorded (runtime.GPU_COMMAND_BUFFERS off: the earlier launch)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    if not args.no_command_buffers:
        enable_gpu_command_buffers()
    enable_compilation_cache()
    run = load_run(args.run_dir)
    policy = Policy.load(run.run_dir / POLICY_FILE)
    baseline = load_baseline(args.baseline, run.run_dir / POLICY_FILE) if args.baseline else None
    sets = state_sets(run, args.states, args.seed)
    report = {"device": jax.devices()[0].device_kind, "run": str(args.run_dir), "repeats": args.repeats, "sets": {}}
    for name, s in sets.items():
        rows = rows_of(s)
        entry = {"numpy": numpy_rows(policy, baseline, rows, args.repeats)}
        if not args.no_jax:
            entry |= jax_rows(run, rows[: args.dp_states], args.repeats, args.unroll)
        report["sets"][name] = entry
        print(f"{name}: {len(rows)} states", json.dumps(entry, indent=None), flush=True)
    if not args.no_jax:
        every = jax.tree.map(lambda *x: np.concatenate(x), *sets.values())
        pick = np.random.default_rng(0).choice(len(every.c1), args.batch, replace=len(every.c1) < args.batch)
        report["batched"] = batched(run, policy, jax.tree.map(lambda x: x[pick], every), args.repeats + 2, baseline,
                                    args.unroll)
        report["batched"]["batch"] = args.batch
        print("batched", json.dumps(report["batched"]), flush=True)
    print(markdown(report))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(report, indent=2))


def markdown(report: dict) -> str:
    """The latency table (ms: median / p90 / p99 / max) of every set and method."""
    first = next(iter(report["sets"].values()))
    cols = [("numpy", "network"), ("numpy", "filter"), ("numpy", "both"), ("numpy", "baseline both")]
    cols += [(k,) for k in first if k.startswith("jax policy")] + [("dp",)]
    cols = [c for c in cols if (c[0] in first and (len(c) == 1 or c[1] in first[c[0]]))]
    head = ["set"] + [" ".join(c) for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, e in report["sets"].items():
        cells = []
        for c in cols:
            s = e[c[0]] if len(c) == 1 else e[c[0]][c[1]]
            cells.append(f"{s['median']:.3f} / {s['p90']:.3f} / {s['p99']:.3f} / {s.get('max', float('nan')):.3f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
