"""A whole fall of the abstract model under a given contact plan, and the one record of planned falls.

Every record here is time-major: a leading contact axis K, then the batch. A fall that is scored (the DP's plans,
the policy's greedy falls, the full-body DP targets) is a ``PlannedFalls``: its plan ((K, B) parts, (K, B, 3)
actions) and the ``FallResult`` that ``replay`` gives for it; any column can be replayed alone. A fall that
teaches (the policy's training rollouts, the DP's experience) is a ``Transitions`` record, one row per contact
phase, which ``transitions`` derives from a replayed plan and ``tuples`` flattens into the buffer's order.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.model.abstract import (
    INVALID_STATE,
    Action,
    FallModel,
    FallState,
    fall_without_stopper,
    phase,
    reward,
    valid_state,
)


@struct.dataclass
class FallResult:
    """A fall under a plan of K contacts (leading axis K on the per-contact fields)."""

    impulses: jax.Array
    """(K, ...) impulse of each planned contact (N s); 0 where the fall was already over."""
    taken: jax.Array
    """(K, ...) bool: the planned contact was executed (the fall was not over before it)."""
    landed: jax.Array
    """(K, ...) bool: the contact's stopper landed."""
    feasible: jax.Array
    """(K, ...) bool: the executed action was feasible (True where not taken)."""
    reasons: jax.Array
    """(K, ...) int32 infeasibility bit flags (``abstract.REASONS``)."""
    ends_fall: jax.Array
    """(K, ...) bool: the fall was over after this contact (it stopped, failed, or was infeasible)."""
    states: FallState
    """States with leading axis K + 1: the state before each contact, then the last one."""
    terminal_impulse: jax.Array
    """Torso impulse after the plan ran out with the fall still going (N s), else 0."""
    max_impulse: jax.Array
    """Largest impulse of the fall, terminal impulse included (N s); 0 if it stopped before any."""
    stopped: jax.Array
    """The fall ended by rotating back (success)."""
    failed: jax.Array
    """The fall ended lying flat (torso impact)."""
    valid: jax.Array
    """Every state of the fall was in the model's domain (``abstract.valid_state``). An invalid fall is not scored:
    its max impulse (and so its reward) is NaN, and it is neither stopped nor failed."""

    @property
    def min_reward(self) -> jax.Array:
        """Minimal reward 1 / (1 + max impulse) over the fall."""
        return reward(self.max_impulse)

    @property
    def n_contacts(self) -> jax.Array:
        """Stoppers that landed."""
        return self.landed.sum(0)


def simulate_fall(model: FallModel, state: FallState, parts, actions: Action) -> FallResult:
    """Roll a fall forward from ``state`` under K planned (body part, action) pairs.

    ``parts`` is (K, ...) int, ``actions`` an Action of (K, ...) arrays, with the
    batch shape ``...`` of the state. Contacts after the fall is over are ignored;
    a negative part ends the plan there. If the plan ends before the fall is over,
    the body falls on with no stopper (``fall_without_stopper``), the same rule as
    an infeasible action. A fall from, or through, a state outside the model's
    domain (``abstract.valid_state``) is flagged invalid and scores NaN.
    """

    def step(carry, plan):
        s, over, ended, stopped, failed, max_j = carry
        c2, a = plan
        nxt, tr = phase(model, s, jnp.maximum(c2, 0), a)
        ended = ended | (c2 < 0)
        taken = ~over & ~ended
        keep = lambda new, old: jnp.where(taken, new, old)  # noqa: E731
        j = keep(tr.impulse, 0.0)
        out = (s, j, taken, taken & tr.landed, keep(tr.feasible, True), keep(tr.reasons, 0), taken & tr.done)
        carry = (jax.tree.map(keep, nxt, s), over | (taken & tr.done), ended, stopped | (taken & tr.stopped),
                 failed | (taken & tr.failed), jnp.maximum(max_j, j))
        return carry, out

    no = jnp.zeros_like(state.theta1, bool)
    carry0 = (state, no, no, no, no, jnp.zeros_like(state.theta1))
    (last, over, _, stopped, failed, max_j), (before, impulses, taken, landed, feasible, reasons, ends_fall) = jax.lax.scan(
        step, carry0, (jnp.asarray(parts, jnp.int32), actions)
    )
    j_end, end_stopped = fall_without_stopper(model, last)
    terminal = jnp.where(over, 0.0, j_end)
    states = jax.tree.map(lambda b, x: jnp.concatenate([b, x[None]], 0), before, last)
    valid = valid_state(model, state) & ~jnp.any((reasons & INVALID_STATE) != 0, 0)
    return FallResult(
        impulses=impulses, taken=taken, landed=landed, feasible=feasible, reasons=reasons, ends_fall=ends_fall, states=states,
        terminal_impulse=terminal, max_impulse=jnp.where(valid, jnp.maximum(max_j, terminal), jnp.nan),
        stopped=valid & (stopped | (~over & end_stopped)), failed=valid & (failed | (~over & ~end_stopped)), valid=valid,
    )


@jax.jit
def _replay_jit(model, state, parts, actions):
    return simulate_fall(model, state, parts, Action.from_array(actions))


def replay(model: FallModel, state: FallState, parts, actions) -> FallResult:
    """Replay plans ((K, B) int parts, -1 after a plan's end; (K, B, 3) actions) from a (B,) batch of states in the
    simulator: the falls, as numpy arrays. The one replay of the project."""
    return jax.tree.map(np.asarray, _replay_jit(model, jax.tree.map(jnp.asarray, state), jnp.asarray(parts, jnp.int32),
                                                jnp.asarray(actions, jnp.float32)))


@dataclasses.dataclass(frozen=True)
class PlannedFalls:
    """A (B,) batch of falls as plans and their replay, numpy arrays, time-major (``record``)."""

    parts: np.ndarray
    """(K, B) int planned/taken body parts; -1 after the plan's end."""
    actions: np.ndarray
    """(K, B, 3) actions (theta2 rad, delta s, rdot m/s); zeros after the end."""
    fall: FallResult
    """The replayed falls (per-contact fields with leading axis K)."""

    @property
    def max_impulse(self) -> np.ndarray:
        return np.asarray(self.fall.max_impulse)

    @property
    def min_reward(self) -> np.ndarray:
        return np.asarray(self.fall.min_reward)


def record(model: FallModel, state: FallState, parts, actions, depth: int | None = None) -> PlannedFalls:
    """Plans ((K, B) parts, (K, B, 3) actions) padded to ``depth`` contacts (default: as given), zero actions after
    each end, and their replay."""
    parts, actions = np.asarray(parts, np.int32), np.asarray(actions, np.float32)
    k, b = parts.shape
    depth = k if depth is None else depth
    p = np.full((depth, b), -1, np.int32)
    a = np.zeros((depth, b, 3), np.float32)
    p[:k], a[:k] = parts, np.where(parts[..., None] >= 0, actions, 0.0)
    return PlannedFalls(parts=p, actions=a, fall=replay(model, state, p, a))


@struct.dataclass
class Transitions:
    """Contact phases of a (B,) batch of falls, time-major (K, B): the tuples (s, a, s', r, c, done) of Algorithm 1."""

    s: FallState
    """(K, B) state before each contact."""
    action: jax.Array
    """(K, B, 3) taken action (theta2, delta, rdot)."""
    part: jax.Array
    """(K, B) chosen body part c (the expert)."""
    reward: jax.Array
    """(K, B) r = 1 / (1 + j)."""
    next: FallState
    """(K, B) state after the contact."""
    done: jax.Array
    """(K, B) the fall was over after this contact."""
    valid: jax.Array
    """(K, B) a transition was taken here (False after a fall's end)."""


def transitions(falls: PlannedFalls) -> Transitions:
    """The transitions of replayed plans: every planned contact that was taken."""
    f = falls.fall
    return Transitions(s=jax.tree.map(lambda x: x[:-1], f.states), action=falls.actions, part=falls.parts,
                       reward=np.asarray(reward(f.impulses)), next=jax.tree.map(lambda x: x[1:], f.states), done=f.ends_fall,
                       valid=f.taken & (falls.parts >= 0))


STATE_FIELDS = ("c1", "theta1", "dtheta1", "r1", "dr1", "t")


def tuples(tr: Transitions) -> dict[str, np.ndarray]:
    """The valid transitions as flat numpy arrays, fall by fall and contact by contact: ``s_<field>`` and
    ``next_<field>`` for every FallState field, ``action`` (N, 3), ``part`` (N,), ``reward`` (N,), ``done`` (N,),
    ``fall`` (N,) the index of the fall in the batch."""
    valid = np.asarray(tr.valid)
    k_idx, b_idx = np.nonzero(valid)
    order = np.lexsort((k_idx, b_idx))
    k_idx, b_idx = k_idx[order], b_idx[order]
    out = {}
    for field in STATE_FIELDS:
        out[f"s_{field}"] = np.asarray(getattr(tr.s, field))[k_idx, b_idx]
        out[f"next_{field}"] = np.asarray(getattr(tr.next, field))[k_idx, b_idx]
    out["action"] = np.asarray(tr.action)[k_idx, b_idx].astype(np.float32)
    out["part"] = np.asarray(tr.part)[k_idx, b_idx].astype(np.int32)
    out["reward"] = np.asarray(tr.reward)[k_idx, b_idx].astype(np.float32)
    out["done"] = np.asarray(tr.done)[k_idx, b_idx]
    out["fall"] = b_idx.astype(np.int32)
    return out
