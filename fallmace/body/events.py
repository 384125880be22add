"""What a full-body fall did at each contact, and what the abstract model said it would: the transfer record.

``ContactLog`` is kept by the rollout (``rollout.step``): for each new contact
(a part that lands and is a successor of the current contact, the event that
moves the pivot) its part, the time of its first touch, the largest 20 ms
window of the whole body's impulse from that touch until the next contact, and
the projected abstract state pivoting on it at the touch and ``WINDOW_S`` later
(once the impact is over). ``Prediction`` is kept by a planning controller: for
each contact it prepared, what the abstract model predicted (part, time,
impulse, the state after the impact, whether the fall ends there).
Both have a fixed number ``MAX_EVENTS`` of slots; later contacts are counted
in ``n`` but not recorded.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from fallmace.model.abstract import FallState

MAX_EVENTS = 6
"""Contacts recorded per fall: the contact graph is acyclic with at most 6 impacts."""


def _states(n: int) -> FallState:
    z = jnp.zeros(n, jnp.float32)
    return FallState(c1=jnp.full(n, -1, jnp.int32), theta1=z, dtheta1=z, r1=z, dr1=z, t=z)


def _put(tree, i, value, write):
    """``tree[i] = value`` where ``write`` (an index past the end is dropped)."""
    i = jnp.where(write, i, MAX_EVENTS)
    return jax.tree.map(lambda a, v: a.at[i].set(jnp.asarray(v, a.dtype), mode="drop"), tree, value)


@struct.dataclass
class ContactLog:
    """The measured contacts of one fall (``MAX_EVENTS`` slots)."""

    n: jax.Array
    """Contacts so far."""
    part: jax.Array
    """(E,) body part of each contact (-1: none)."""
    time: jax.Array
    """(E,) time of its first touch (s since the push began; inf: none)."""
    impulse: jax.Array
    """(E,) largest 20 ms window of the whole body's impulse from the touch until the next contact (N s)."""
    at_touch: FallState
    """(E,) the robot's state projected about the new contact at its first touch (what the policy is queried on)."""
    settled: FallState
    """(E,) the same ``WINDOW_S`` after the touch, when the impact is over (c1 = -1 if the next contact came first or
    the fall ended before)."""
    since: jax.Array
    """Steps since the last contact."""


def log_init() -> ContactLog:
    return ContactLog(n=jnp.int32(0), part=jnp.full(MAX_EVENTS, -1, jnp.int32), time=jnp.full(MAX_EVENTS, jnp.inf),
                      impulse=jnp.zeros(MAX_EVENTS), at_touch=_states(MAX_EVENTS), settled=_states(MAX_EVENTS),
                      since=jnp.int32(0))


def log_update(log: ContactLog, new, part, time, window, state: FallState, settle_steps: int) -> ContactLog:
    """One physics step: ``new`` a contact of ``part`` began at ``time``; ``window`` the whole body's 20 ms window
    after the step (N s); ``state`` the robot projected about the current contact after the step."""
    since = jnp.where(new, 0, log.since + 1)
    log = log.replace(part=_put(log.part, log.n, part, new), time=_put(log.time, log.n, time, new),
                      impulse=_put(log.impulse, log.n, 0.0, new), at_touch=_put(log.at_touch, log.n, state, new),
                      n=log.n + new.astype(jnp.int32), since=since)
    last = log.n - 1
    current = jnp.where(last >= 0, log.impulse[jnp.maximum(last, 0)], 0.0)
    impulse = _put(log.impulse, last, jnp.maximum(current, window), last >= 0)
    settled = _put(log.settled, last, state, (last >= 0) & (since == settle_steps))
    return log.replace(impulse=impulse, settled=settled)


@struct.dataclass
class Prediction:
    """What the abstract model predicted for each contact a controller prepared (``MAX_EVENTS`` slots, indexed by the
    contact's place in the fall's ``ContactLog``)."""

    part: jax.Array
    """(E,) planned stopper (-1: none planned for that contact)."""
    time: jax.Array
    """(E,) predicted time of its impact (s since the push began)."""
    impulse: jax.Array
    """(E,) predicted impulse j (N s)."""
    after: FallState
    """(E,) predicted state just after the impact (pivoting on the stopper)."""
    ends: jax.Array
    """(E,) the abstract model ends the fall at this contact (stopped, lying flat or infeasible)."""
    stops: jax.Array
    """(E,) ... by rotating back (a safe stop)."""
    feasible: jax.Array
    """(E,) the planned action was feasible."""
    before: FallState
    """(E,) the abstract state the contact was planned from."""
    action: jax.Array
    """(E, 3) the planned action (theta2 rad, delta s, rdot m/s)."""


def prediction_init() -> Prediction:
    e = MAX_EVENTS
    no = jnp.zeros(e, bool)
    return Prediction(part=jnp.full(e, -1, jnp.int32), time=jnp.full(e, jnp.nan), impulse=jnp.full(e, jnp.nan),
                      after=_states(e), ends=no, stops=no, feasible=no, before=_states(e), action=jnp.zeros((e, 3)))


def predict(pred: Prediction, write, index, part, after: FallState, transition, before: FallState, action) -> Prediction:
    """Record, where ``write``, the prediction for contact ``index``: stopper ``part`` planned from ``before`` with
    ``action`` (3,), the phase's next state ``after`` and its ``abstract.Transition``."""
    value = Prediction(part=part, time=after.t, impulse=transition.impulse, after=after, ends=transition.done,
                       stops=transition.stopped, feasible=transition.feasible, before=before, action=action)
    return jax.tree.map(lambda old, v: _put(old, index, v, write), pred, value)


def plan_prediction(plans) -> Prediction:
    """The prediction of open-loop plans (``fall.PlannedFalls``, time-major (K, B)): planned contact k is the fall's
    contact k. Batch-major (B, E) numpy out, the first ``MAX_EVENTS`` contacts."""
    import numpy as np

    fall = plans.fall
    k = min(plans.parts.shape[0], MAX_EVENTS)

    def pad(x, fill=None):  # (K, B, ...) -> (B, E, ...), the missing contacts filled
        x = np.swapaxes(np.asarray(x)[:k], 0, 1)
        fill = (-1 if x.dtype.kind == "i" else False if x.dtype.kind == "b" else np.nan) if fill is None else fill
        return np.concatenate([x, np.full((x.shape[0], MAX_EVENTS - k, *x.shape[2:]), fill, x.dtype)], 1)

    taken = np.asarray(fall.taken)
    feasible = taken & np.asarray(fall.feasible)
    ends = taken & np.asarray(fall.ends_fall)
    states = jax.tree.map(np.asarray, fall.states)
    after = jax.tree.map(lambda x: x[1:], states)
    after = after.replace(c1=np.where(np.asarray(fall.landed), after.c1, -1))
    return Prediction(part=pad(np.where(taken, plans.parts, -1)), time=pad(np.where(taken, after.t, np.nan)),
                      impulse=pad(np.where(taken, fall.impulses, np.nan)), after=jax.tree.map(pad, after), ends=pad(ends),
                      stops=pad(ends & feasible & ~np.asarray(fall.failed)[None]), feasible=pad(feasible),
                      before=jax.tree.map(lambda x: pad(x[:-1]), states), action=pad(plans.actions))
