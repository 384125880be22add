"""How close to the feasibility boundary the DP's actions lie.

    python benchmarks/dp_margin.py RUN_DIR/dp_experience.npz

Re-simulates every DP tuple with Gaussian noise of a fraction of each action's
range added (clipped to the box) and reports how many stay feasible. A policy
that imitates the DP needs about that precision.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.model.abstract import NOT_IN_TABLE, UNREACHABLE, Action, FallState, action_box, make_model, phase
from fallmace.model.feasibility import load_tables
from fallmace.learning.learner import STATE_FIELDS
from fallmace.planning.planner import load_experience
from fallmace.model.robot import load_robot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experience")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.005, 0.01, 0.02, 0.05])
    args = ap.parse_args()
    spec = load_robot("bioloidgp")
    model = make_model(spec, load_tables(spec))
    t, _ = load_experience(args.experience)
    s = FallState(**{f: jnp.asarray(t[f"s_{f}"]) for f in STATE_FIELDS})
    c, a = jnp.asarray(t["part"]), jnp.asarray(t["action"])
    lo, hi = action_box(model, s.c1, c)
    run = jax.jit(lambda x: phase(model, s, c, Action.from_array(x))[1])
    print(f"{len(c)} DP tuples")
    for eps in args.noise:
        tr = run(jnp.clip(a + eps * (hi - lo) * jax.random.normal(jax.random.key(0), a.shape), lo, hi))
        r = np.asarray(tr.reasons)
        print(f"noise {eps:5.3f} of range: feasible {np.mean(r == 0):.3f} (table {np.mean(r & NOT_IN_TABLE > 0):.3f}, "
              f"reachability {np.mean(r & UNREACHABLE > 0):.3f}), mean reward {float(np.mean(1 / (1 + np.asarray(tr.impulse)))):.3f}")


if __name__ == "__main__":
    main()
