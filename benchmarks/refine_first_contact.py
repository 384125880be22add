"""An upper bound for a query-time refinement of the MACE policy's first contact (the policy from two feet).

    python benchmarks/refine_first_contact.py RUN_DIR [--window 0.05] [--grid 7,7,9] [--n 1000]

Per stance, ``--n`` held-out states of that stance alone (seed 2018): the greedy policy's first-contact action is
replaced by the best of a local grid around it (theta2 and delta within +-window of their ranges, the rod speed
within +-3 window), each candidate scored in the abstract model by its one contact phase (the phase's reward where
it ends the fall, else min(reward, the critics' best value of the next state)); then the greedy policy plans the
rest. Printed against the DP on the same states. The JAX experiment behind docs/training.md, "Per stance": the
refinement is not part of the policy's query yet.
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from fallmace import paper
from fallmace.evaluation.compare import evaluate_both
from fallmace.evaluation.stance_diagnosis import after_first, joined_impulse
from fallmace.experiment import load_run
from fallmace.infra.export_format import offsets as grid_offsets
from fallmace.learning import learner, mace
from fallmace.model.abstract import Action, action_box, phase, reward
from fallmace.model.fall import record
from fallmace.model.initial import fixed_states, one_stance


def refined_first_actions(exp, params, states, first_parts, first_actions, window: float, grid) -> np.ndarray:
    """(B, 3) the best candidate of the local grid around each first action (the action itself where none is
    safe), scored as the module docstring says."""
    nt, nd, nr = grid
    s = jax.tree.map(jnp.asarray, states)
    lo, hi = (np.asarray(x) for x in action_box(exp.model, s.c1, jnp.asarray(first_parts)))
    offsets = (grid_offsets(nt, window), grid_offsets(nd, window), grid_offsets(nr, 3 * window))
    axes = []
    for k in range(3):
        shape = [1, 1, 1]
        shape[k] = -1
        o = offsets[k].reshape(1, *shape)
        axes.append(np.clip(first_actions[:, k, None, None, None] + o * (hi - lo)[:, k, None, None, None],
                            lo[:, k, None, None, None], hi[:, k, None, None, None]))
    theta2, delta, rdot = np.broadcast_arrays(*axes)
    grow = lambda x: jnp.asarray(x)[:, None, None, None]  # noqa: E731

    @jax.jit
    def score(st, c2, t, d, r):
        nxt, tr = phase(exp.model, st, c2, Action(t, d, r))
        v = mace.masked_values(exp.model, exp.net, params["critic"], nxt).max(-1)
        v = jnp.where(jnp.isfinite(v), v, -1.0)
        safe = tr.feasible & ~tr.failed
        return jnp.where(safe, jnp.where(tr.done, tr.reward, jnp.minimum(tr.reward, v)), -jnp.inf)

    sc = np.asarray(score(jax.tree.map(grow, s), grow(first_parts), jnp.asarray(theta2), jnp.asarray(delta),
                          jnp.asarray(rdot))).reshape(len(first_parts), -1)
    best, found = sc.argmax(1), np.isfinite(sc.max(1))
    pick = lambda z: z.reshape(len(first_parts), -1)[np.arange(len(first_parts)), best]  # noqa: E731
    return np.where(found[:, None], np.stack([pick(theta2), pick(delta), pick(rdot)], 1), first_actions)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=pathlib.Path)
    ap.add_argument("--window", type=float, default=0.05, help="half-width of theta2's and delta's grid (box units)")
    ap.add_argument("--grid", default="7,7,9", help="candidates of theta2, delta and the rod speed (odd: the action "
                    "itself is the middle one; 1: that component kept)")
    ap.add_argument("--n", type=int, default=1000, help="held-out states per stance")
    args = ap.parse_args()
    grid = tuple(int(x) for x in args.grid.split(","))
    run = load_run(args.run_dir)
    exp, params = run.experiment, run.params
    for i, st in enumerate(exp.spec.stances):
        states = fixed_states(one_stance(exp.start, i), paper.TEST_SEED, args.n)
        falls = evaluate_both(exp, params, states)
        pol, dp_ = falls["policy"], falls["dp"]
        parts = np.clip(pol.parts[0], 0, None)
        first = refined_first_actions(exp, params, states, parts, pol.actions[0], args.window, grid)
        one = record(exp.model, states, pol.parts[:1], first[None])  # the refined first contact, then the policy
        rest = learner.greedy_falls(exp.net, exp.model, params, after_first(one), max(exp.depth - 1, 1))
        total = joined_impulse(one, rest)
        r = np.asarray(reward(total))
        print(f"{st.name}: reward policy {pol.min_reward.mean():.4f}, refined {r.mean():.4f}, DP "
              f"{dp_.min_reward.mean():.4f} ({r.mean() / dp_.min_reward.mean():.1%} of the DP's, was "
              f"{pol.min_reward.mean() / dp_.min_reward.mean():.1%}); max impulse {pol.max_impulse.mean():.3f} -> "
              f"{total.mean():.3f} (DP {dp_.max_impulse.mean():.3f})")


if __name__ == "__main__":
    main()
