"""The abstract model's jitted hot paths: one contact phase, a replayed plan, the action filter's candidate grid.

    python benchmarks/model.py [--n 100000] [--repeats 7] [--out FILE.json]

BioloidGP with the default tables and model settings. ``phase``: ``--n`` random
(state, edge, in-box action) triples in one call; ``replay``: a 4-contact plan
per state on ``--n / 25`` states (``fall.replay``, the scorer of every fall);
``filter``: the action filter (11 delta x 21 theta2 candidates, the policy's
default grid) on ``--n / 100`` states. Each is compiled first, then timed
``--repeats`` times; the median wall time is reported (ms per call). Run it at
two commits in turn, several rounds, to compare them on the same machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.config import ActionFilterConfig
from fallmace.infra.runtime import enable_compilation_cache
from fallmace.learning.action_filter import filter_action
from fallmace.model.abstract import Action, FallState, action_box, make_model, phase
from fallmace.model.fall import simulate_fall
from fallmace.model.feasibility import load_tables
from fallmace.model.robot import load_robot


def random_inputs(model, n: int, seed: int):
    """n states on random graph edges with random in-box actions: (state, c2, action)."""
    edges = np.argwhere(np.asarray(model.successors))
    rng = np.random.default_rng(seed)
    e = edges[rng.integers(0, len(edges), n)]
    f = np.float32
    s = FallState(
        c1=jnp.asarray(e[:, 0], jnp.int32),
        theta1=jnp.asarray(rng.uniform(-0.2, 0.6, n), f),
        dtheta1=jnp.asarray(rng.uniform(0.2, 4.0, n), f),
        r1=jnp.asarray(rng.uniform(0.08, 0.2, n), f),
        dr1=jnp.zeros(n, f),
        t=jnp.asarray(rng.uniform(0.0, 0.4, n), f),
    )
    c2 = jnp.asarray(e[:, 1], jnp.int32)
    lo, hi = action_box(model, s.c1, c2)
    return s, c2, Action.from_array(lo + jnp.asarray(rng.uniform(0, 1, (n, 3)), f) * (hi - lo))


def median_ms(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    enable_compilation_cache()
    spec = load_robot("bioloidgp")
    model = make_model(spec, load_tables(spec))
    s, c2, a = random_inputs(model, args.n, 0)
    k, nb = 4, args.n // 25
    sb, _, _ = random_inputs(model, nb, 1)
    parts = jnp.asarray(np.random.default_rng(2).integers(0, model.n_parts, (k, nb)), jnp.int32)
    lo, hi = action_box(model, jnp.broadcast_to(sb.c1, (k, nb)), parts)
    plan = Action.from_array(lo + jnp.asarray(np.random.default_rng(3).uniform(0, 1, (k, nb, 3)), jnp.float32) * (hi - lo))
    nf = args.n // 100
    sf, c2f, af = random_inputs(model, nf, 4)
    cfg = ActionFilterConfig()
    cases = {
        f"phase ({args.n})": (jax.jit(lambda s, c, a: phase(model, s, c, a)), (s, c2, a)),
        f"replay ({nb} x {k} contacts)": (jax.jit(lambda s, p, a: simulate_fall(model, s, p, a).max_impulse), (sb, parts, plan)),
        f"filter ({nf} x {cfg.n_delta * cfg.n_theta2} candidates)": (
            jax.jit(lambda s, c, a: filter_action(model, cfg, s, c, a)),
            (sf, c2f, af),
        ),
    }
    rows = [{"case": name, "ms": median_ms(fn, fn_args, args.repeats)} for name, (fn, fn_args) in cases.items()]
    for r in rows:
        print(f"{r['case']:40s} {r['ms']:10.2f} ms")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
