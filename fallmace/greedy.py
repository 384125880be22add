"""A myopic baseline: at every contact, the feasible action of a grid with the smallest impulse.

It looks one contact ahead only, so it is no substitute for the DP planner; it
exercises the vectorised simulator (all grid actions of a contact at once) and
gives a fall to show before anything is trained.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fallmace.abstract import Action, FallModel, FallState, phase


def action_grid(model: FallModel, c1, n_theta2: int = 21, n_rdot: int = 5):
    """Every (c2, theta2, delta, rdot) of a grid over all parts: (N,) parts and (N,) Action.

    theta2 spans each edge's range (non-edges get a grid of zeros and are infeasible),
    delta every integrator step up to delta_max.
    """
    n_delta = model.n_substeps - 1
    parts = jnp.arange(model.n_parts)
    u = jnp.linspace(0.0, 1.0, n_theta2)
    theta2 = model.theta2_lo[c1][:, None] + u[None] * (model.theta2_hi[c1] - model.theta2_lo[c1])[:, None]
    delta = jnp.arange(1, n_delta + 1) * model.dt
    rdot = jnp.linspace(-1.0, 1.0, n_rdot) * model.rdot_max
    shape = (model.n_parts, n_theta2, n_delta, n_rdot)
    p = jnp.broadcast_to(parts[:, None, None, None], shape)
    th = jnp.broadcast_to(theta2[:, :, None, None], shape)
    d = jnp.broadcast_to(delta[None, None, :, None], shape)
    r = jnp.broadcast_to(rdot[None, None, None, :], shape)
    return p.ravel(), Action(th.ravel(), d.ravel(), r.ravel())


def greedy_step(model: FallModel, state: FallState, n_theta2: int = 21, n_rdot: int = 5):
    """The grid action of a single state whose feasible stopper lands with the least impulse.

    Returns (part, Action, found): ``found`` is False when no grid action lands.
    """
    parts, actions = action_grid(model, state.c1, n_theta2, n_rdot)
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, parts.shape), state)
    _, tr = phase(model, batch, parts, actions)
    score = jnp.where(tr.landed, tr.impulse, jnp.inf)
    best = jnp.argmin(score)
    return parts[best], jax.tree.map(lambda x: x[best], actions), jnp.isfinite(score[best])


def greedy_plan(model: FallModel, state: FallState, n_contacts: int = 6, n_theta2: int = 21, n_rdot: int = 5):
    """A plan of ``n_contacts`` greedy contacts from a single state: (parts (K,), Action (K,))."""

    def step(s, _):
        part, action, found = greedy_step(model, s, n_theta2, n_rdot)
        nxt, tr = phase(model, s, part, action)
        nxt = jax.tree.map(lambda a, b: jnp.where(found & ~tr.done, a, b), nxt, s)
        return nxt, (part, action)

    _, (parts, actions) = jax.lax.scan(step, state, None, length=n_contacts)
    return parts, actions
