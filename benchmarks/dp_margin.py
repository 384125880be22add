"""How close to the feasibility boundary the DP's actions lie.

    python benchmarks/dp_margin.py RUN_DIR            # or RUN_DIR/dp_experience.npz

Re-simulates every DP tuple of a run (its ``dp_experience.npz``) in the run's
own abstract model (robot, kinematic tables and model settings from its
``config.json``, built by ``fallmace.experiment.build_experiment``) with
Gaussian noise of a fraction of each action's range added (clipped to the box)
and reports how many stay feasible. A policy that imitates the DP needs about
that precision. The run need not have finished.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.experiment import build_experiment, read_config
from fallmace.learning.training import EXPERIENCE
from fallmace.model.abstract import NOT_IN_TABLE, UNREACHABLE, Action, FallState, action_box, phase
from fallmace.model.fall import STATE_FIELDS
from fallmace.planning.planner import load_experience


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help=f"a run directory written by train.py, or its {EXPERIENCE}")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.005, 0.01, 0.02, 0.05])
    ap.add_argument("--cache-dir", default="", help="cache of derived robot data (default: the run's)")
    args = ap.parse_args()
    path = pathlib.Path(args.run)
    run_dir, experience = (path.parent, path) if path.is_file() else (path, path / EXPERIENCE)
    try:
        config = read_config(run_dir)
    except ValueError as e:
        raise SystemExit(f"dp_margin.py: {e}") from None
    if not experience.is_file():
        raise SystemExit(f"dp_margin.py: {run_dir} holds no {EXPERIENCE} yet")
    if args.cache_dir:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, cache_dir=args.cache_dir))
    model = build_experiment(config).model
    t, _ = load_experience(experience)
    s = FallState(**{f: jnp.asarray(t[f"s_{f}"]) for f in STATE_FIELDS})
    c, a = jnp.asarray(t["part"]), jnp.asarray(t["action"])
    lo, hi = action_box(model, s.c1, c)
    run = jax.jit(lambda x: phase(model, s, c, Action.from_array(x))[1])
    print(f"{len(c)} DP tuples of {run_dir} (robot {config.robot}; {config.model.integrator} steps of {config.model.dt} s; "
          f"kinematic tables of {config.tables.n_samples} poses, dilation {config.tables.dilation})")
    for eps in args.noise:
        tr = run(jnp.clip(a + eps * (hi - lo) * jax.random.normal(jax.random.key(0), a.shape), lo, hi))
        r = np.asarray(tr.reasons)
        print(f"noise {eps:5.3f} of range: feasible {np.mean(r == 0):.3f} (table {np.mean(r & NOT_IN_TABLE > 0):.3f}, "
              f"reachability {np.mean(r & UNREACHABLE > 0):.3f}), "
              f"mean reward {float(np.mean(1 / (1 + np.asarray(tr.impulse)))):.3f}")


if __name__ == "__main__":
    main()
