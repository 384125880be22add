"""The policy's action filter: replace an infeasible action by the nearest feasible one (``ActionFilterConfig``).

A grid of n_delta x n_theta2 candidates spans +-window of each range around
the action (clipped to the box; rdot kept). One free phase per delta candidate
serves all its theta2 candidates (``abstract.phase`` runs the free phase on the
broadcast shape of the state, delta and rdot only). Among the feasible
candidates the one nearest to the action in box-normalised (theta2, delta)
wins; the action itself is a candidate (odd grid counts), so a feasible action
is returned unchanged. Where no candidate is feasible the action is returned.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fallmace.config import ActionFilterConfig
from fallmace.infra.export_format import RESCUE_N_DELTA, RESCUE_N_RDOT, RESCUE_N_THETA2, offsets
from fallmace.model.abstract import Action, FallModel, FallState, action_box, phase


def candidates(model: FallModel, config: ActionFilterConfig, c1, c2, action: Action):
    """(theta2 (..., 1, n_theta2), delta (..., n_delta, 1)) candidates around ``action``, inside the box."""
    lo, hi = action_box(model, c1, c2)
    span = jnp.maximum(hi - lo, 1e-12)  # 0 on non-edges, where nothing is feasible
    off_t = offsets(config.n_theta2, config.window)
    off_d = offsets(config.n_delta, config.window)
    theta2 = jnp.clip(action.theta2[..., None] + off_t * span[..., :1], lo[..., :1], hi[..., :1])[..., None, :]
    delta = jnp.clip(action.delta[..., None] + off_d * span[..., 1:2], lo[..., 1:2], hi[..., 1:2])[..., :, None]
    return theta2, delta, span


def filter_action(model: FallModel, config: ActionFilterConfig, state: FallState, c2, action: Action) -> tuple[Action, jax.Array]:
    """The nearest feasible action to ``action`` for contact ``c2`` from ``state`` (any batch shape).

    Returns (action, feasible): the filtered action (the given one where it is
    feasible or nothing near it is) and whether the returned action is feasible.
    """
    action, feasible, _ = filter_action_outcome(model, config, state, c2, action)
    return action, feasible


def filter_action_outcome(model: FallModel, config: ActionFilterConfig, state: FallState, c2,
                          action: Action) -> tuple[Action, jax.Array, jax.Array]:
    """``filter_action`` and the returned action's ``failed`` (the body lies flat before its stopper lands), from
    the same candidate phases: (action, feasible, failed), as ``phase`` of the returned action would give them."""
    c2 = jnp.asarray(c2, jnp.int32)
    if config.window == 0:
        _, tr = phase(model, state, c2, action)
        return action, tr.feasible, tr.failed
    theta2, delta, span = candidates(model, config, state.c1, c2, action)
    grid = lambda x: jnp.asarray(x)[..., None, None]  # noqa: E731
    _, tr = phase(model, jax.tree.map(grid, state), grid(c2), Action(theta2, delta, grid(action.rdot)))
    dist = ((theta2 - grid(action.theta2)) / grid(span[..., 0])) ** 2 + ((delta - grid(action.delta)) / grid(span[..., 1])) ** 2
    dist = jnp.where(tr.feasible, dist, jnp.inf).reshape(*dist.shape[:-2], -1)
    best = jnp.argmin(dist, -1)
    found = jnp.isfinite(jnp.min(dist, -1))
    pick_t = jnp.take_along_axis(jnp.broadcast_to(theta2, tr.feasible.shape).reshape(dist.shape), best[..., None], -1)[..., 0]
    pick_d = jnp.take_along_axis(jnp.broadcast_to(delta, tr.feasible.shape).reshape(dist.shape), best[..., None], -1)[..., 0]
    out = Action(theta2=jnp.where(found, pick_t, action.theta2), delta=jnp.where(found, pick_d, action.delta), rdot=action.rdot)
    # Where nothing is feasible the action itself (the middle candidate) is returned: infeasible, and its failed is
    # the no-stopper fall's, which the middle candidate holds.
    middle = (config.n_delta // 2) * config.n_theta2 + config.n_theta2 // 2
    failed = jnp.take_along_axis(tr.failed.reshape(dist.shape), jnp.where(found, best, middle)[..., None], -1)[..., 0]
    return out, found, failed


def box_grid(model: FallModel, c1, c2) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The rescue search's candidates over the whole box of edge c1 -> c2, evenly spaced with both ends included
    (``export_format.rescue_axis``): theta2 (..., 1, 1, RESCUE_N_THETA2), delta (..., 1, RESCUE_N_DELTA, 1) and rdot
    (RESCUE_N_RDOT, 1, 1), the grid's axes (rdot, delta, theta2) last."""
    lo, hi = action_box(model, c1, c2)
    axis = lambda i, n: lo[..., i, None] + (hi - lo)[..., i, None] * jnp.linspace(0.0, 1.0, n)  # noqa: E731
    rdot = model.rdot_max * jnp.linspace(-1.0, 1.0, RESCUE_N_RDOT)
    return axis(0, RESCUE_N_THETA2)[..., None, None, :], axis(1, RESCUE_N_DELTA)[..., None, :, None], rdot[:, None, None]
