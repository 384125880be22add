"""The abstract falling model of Ha & Liu (2015): a telescopic inverted pendulum and a stopper.

Pure JAX, elementwise: every function takes states and actions of any common
batch shape (or none) and works under ``jit`` and ``vmap``. The equations are
those of Ha & Liu (IROS 2015); ``docs/model.md`` lists them with the decisions
taken where the papers are silent. Units: metres, seconds, radians, kilograms,
N s for impulses. Angles from the vertical, forward positive, wrapped to (-pi, pi].

One MDP step is one contact phase (``phase``): the pendulum falls about the
current contact ``c1`` for ``delta`` seconds with the rod speed held at
``rdot``, then the stopper ``c2`` lands at angle ``theta2``, an inelastic
vertical impulse ``j`` acts at its tip, and the tip becomes the new pivot.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.config import ModelConfig
from fallmace.model.feasibility import KinematicTables
from fallmace.model.robot import RobotSpec

HALF_PI = np.pi / 2

# Reasons an action is infeasible (bit flags of ``Transition.reasons``).
NOT_AN_EDGE = 1  # c1 -> c2 is not an edge of the contact graph
OUT_OF_BOX = 2  # theta2, delta or rdot outside the action box of the edge
ROD_COLLAPSE = 4  # the rod would shrink below min_rod_length during the phase
NO_GROUND_HIT = 8  # the stopper does not reach the ground: cos(theta1 + theta2) >= 0 or r2 <= 0
NOT_IN_TABLE = 16  # (r1, r2, theta2) is outside the edge's kinematic table
UNREACHABLE = 32  # |theta2 - theta2_hat| >= (t + delta) * reach_rate
NO_IMPACT = 64  # the tip does not move down (ydot2 >= 0), so there is no impact
INVALID_STATE = 128  # the state is not in the model's domain (``valid_state``): nothing is scored (impulse NaN)
REASONS = {NOT_AN_EDGE: "not an edge", OUT_OF_BOX: "outside the action box", ROD_COLLAPSE: "rod collapses",
           NO_GROUND_HIT: "stopper misses the ground", NOT_IN_TABLE: "not in the kinematic table",
           UNREACHABLE: "unreachable in time", NO_IMPACT: "tip not moving down",
           INVALID_STATE: "invalid state (not finite, or c1 not a body part)"}


@struct.dataclass
class FallState:
    """State of the abstract model at the start of a contact phase (any batch shape)."""

    c1: jax.Array
    """Current contact body part (int32 index into ``RobotSpec.parts``)."""
    theta1: jax.Array
    """Rod angle from the vertical, forward positive (rad)."""
    dtheta1: jax.Array
    """Rod angular velocity (rad/s)."""
    r1: jax.Array
    """Pivot-to-COM rod length (m)."""
    dr1: jax.Array
    """Measured radial COM velocity along the rod (m/s); the next phase's rod speed is the action's."""
    t: jax.Array
    """Time since the fall began (s); used by the reachability test only."""


@struct.dataclass
class Action:
    """A contact phase's continuous action; the next body part c2 is passed beside it."""

    theta2: jax.Array
    """Stopper angle between the rod's extension and the COM->tip rod at impact (rad)."""
    delta: jax.Array
    """Duration of the phase before the stopper lands (s)."""
    rdot: jax.Array
    """Rod speed command rdot1^d held during the phase (m/s)."""

    def as_array(self) -> jax.Array:
        return jnp.stack([self.theta2, self.delta, self.rdot], axis=-1)

    @staticmethod
    def from_array(a) -> Action:
        a = jnp.asarray(a)
        return Action(a[..., 0], a[..., 1], a[..., 2])


@struct.dataclass
class Transition:
    """Outcome of one contact phase."""

    impulse: jax.Array
    """Impulse of this phase (N s): the stopper's, the torso's on failure or infeasibility, or 0."""
    landed: jax.Array
    """The stopper landed: the impulse is its contact's, and the next state pivots on it."""
    done: jax.Array
    """The fall is over (stopped, failed, or the action was infeasible)."""
    stopped: jax.Array
    """The fall ended with the body rotating back (success)."""
    failed: jax.Array
    """The fall ended with the body lying flat (torso impact)."""
    feasible: jax.Array
    """The action was feasible."""
    reasons: jax.Array
    """Bit flags of the infeasibility reasons (module constants), 0 when feasible."""

    @property
    def reward(self) -> jax.Array:
        return reward(self.impulse)


@struct.dataclass
class FallModel:
    """Parameters of the abstract model for one robot (a pytree; arrays may be batched)."""

    mass: jax.Array
    inertia: jax.Array
    gravity: jax.Array
    rdot_max: jax.Array
    delta_min: jax.Array
    delta_max: jax.Array
    reach_rate: jax.Array
    min_rod_length: jax.Array
    successors: jax.Array
    """(P, P) bool contact graph."""
    edge_index: jax.Array
    """(P, P) int32 table index of each edge, -1 for non-edges."""
    occupancy: jax.Array
    """(E, nr, nr, ntheta) bool kinematic tables."""
    theta2_lo: jax.Array
    """(P, P) lower bound of theta2 per edge (rad)."""
    theta2_hi: jax.Array
    """(P, P) upper bound of theta2 per edge (rad)."""
    theta2_hat: jax.Array
    """(P, P) reference stopper angle of the reachability test (rad)."""
    table_lo: jax.Array
    """(3,) lower edges of the (r1, r2, theta2) table axes."""
    table_hi: jax.Array
    """(3,) upper edges of the table axes."""
    dt: float = struct.field(pytree_node=False, default=0.005)
    integrator: str = struct.field(pytree_node=False, default="euler")
    n_substeps: int = struct.field(pytree_node=False, default=201)
    """Integrator steps of the longest phase: ceil(delta_max / dt) + 1."""
    unroll: int = struct.field(pytree_node=False, default=1)
    """Integrator steps per iteration of the free phase's loop: more means fewer iterations (on a GPU each costs a
    launch and a sync) for more code; the same arithmetic, the same results (steps past an entry's end are no-ops).
    ``make_model`` takes ``free_phase_unroll()``: 8 on a GPU, 1 on a CPU."""

    @property
    def n_parts(self) -> int:
        return self.successors.shape[0]


GPU_FREE_PHASE_UNROLL = 8
"""``FallModel.unroll`` on a GPU: a MACE iteration 3.4x faster on an H200 than at 1 (4.8x with XLA's command
buffers; BENCHMARKS.md, "The GPU's iteration"). On a CPU a loop iteration costs nothing to launch and the unrolled
body only lengthens compilation, so there it is 1."""


def free_phase_unroll() -> int:
    """``FallModel.unroll`` for JAX's default backend: ``GPU_FREE_PHASE_UNROLL`` on a GPU, else 1."""
    return GPU_FREE_PHASE_UNROLL if jax.default_backend() in ("gpu", "cuda", "rocm") else 1


def make_model(spec: RobotSpec, tables: KinematicTables, config: ModelConfig = ModelConfig()) -> FallModel:
    """The abstract model of a robot: its derived spec, its tables and the model settings; the free phase's unroll
    for the backend (``free_phase_unroll``)."""
    n = len(spec.parts)
    edge_index = np.full((n, n), -1, np.int32)
    lo, hi = np.zeros((n, n)), np.zeros((n, n))
    for e, (c1, c2) in enumerate(tables.edges):
        edge_index[c1, c2] = e
        lo[c1, c2], hi[c1, c2] = tables.theta2_range[e]
    tc = tables.config
    f = jnp.float32
    return FallModel(
        mass=f(spec.mass), inertia=f(spec.inertia), gravity=f(config.gravity), rdot_max=f(config.rdot_max),
        delta_min=f(config.delta_min), delta_max=f(config.delta_max), reach_rate=f(config.reach_rate),
        min_rod_length=f(config.min_rod_length), successors=jnp.asarray(spec.successors),
        edge_index=jnp.asarray(edge_index), occupancy=jnp.asarray(tables.occupancy),
        theta2_lo=jnp.asarray(lo, f), theta2_hi=jnp.asarray(hi, f), theta2_hat=jnp.asarray(spec.theta2_hat, f),
        table_lo=jnp.asarray([tc.r_min, tc.r_min, tc.theta2_min], f),
        table_hi=jnp.asarray([tc.r_max, tc.r_max, tc.theta2_max], f),
        dt=config.dt, integrator=config.integrator,
        n_substeps=int(np.ceil(config.delta_max / config.dt - 1e-9)) + 1, unroll=free_phase_unroll(),
    )


def wrap(a):
    """Wrap angles to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


def wrap_once(a):
    """Wrap angles in (-3 pi, 3 pi] to (-pi, pi] (cheaper than ``wrap``)."""
    return jnp.where(a > jnp.pi, a - 2 * jnp.pi, jnp.where(a <= -jnp.pi, a + 2 * jnp.pi, a))


def valid_state(model: FallModel, state: FallState):
    """Whether a state is one the model can score: every field finite and c1 a body part index in [0, P).

    An invalid state is never scored as a fall: ``phase`` flags it ``INVALID_STATE`` (infeasible, done, neither
    stopped nor failed) with a NaN impulse, and ``fall_without_stopper`` gives it a NaN impulse; a negative or
    too large c1 never wraps or clamps to another part. Concrete states are refused earlier, with the field named,
    by ``initial.check_state``.
    """
    finite = (jnp.isfinite(state.theta1) & jnp.isfinite(state.dtheta1) & jnp.isfinite(state.r1) & jnp.isfinite(state.dr1)
              & jnp.isfinite(state.t))
    return finite & (state.c1 >= 0) & (state.c1 < model.n_parts)


def reward(impulse):
    """Per-contact reward r = 1 / (1 + j)."""
    return 1.0 / (1.0 + impulse)


# ----------------------------------------------------------------------------- the free pendulum


def _derivative(g, y, rdot):
    """d/dt of (theta1, dtheta1, r1): theta1'' = (g sin theta1 - 2 r1' theta1') / r1, r1' = rdot."""
    theta, dtheta, r = y
    return dtheta, (g * jnp.sin(theta) - 2.0 * rdot * dtheta) / r, rdot


def integrate(model: FallModel, theta, dtheta, r, rdot, h):
    """One integrator step of length h (s); returns (theta, dtheta, r)."""
    y = (theta, dtheta, r)

    def axpy(a, x, b):
        return tuple(xi + a * bi for xi, bi in zip(x, b))

    k1 = _derivative(model.gravity, y, rdot)
    if model.integrator == "euler":
        return axpy(h, y, k1)
    k2 = _derivative(model.gravity, axpy(h / 2, y, k1), rdot)
    k3 = _derivative(model.gravity, axpy(h / 2, y, k2), rdot)
    k4 = _derivative(model.gravity, axpy(h, y, k3), rdot)
    return tuple(yi + h / 6 * (a + 2 * b + 2 * c + d) for yi, a, b, c, d in zip(y, k1, k2, k3, k4))


def com_velocity(theta, dtheta, r, rdot):
    """COM velocity (xdot1, ydot1) of the rod about its pivot (m/s)."""
    s, c = jnp.sin(theta), jnp.cos(theta)
    return rdot * s + r * c * dtheta, rdot * c - r * s * dtheta


def advance(model: FallModel, theta, dtheta, r, rdot, h):
    """One integrator step and what it ends: ((theta, dtheta, r), failed, stopped, torso impulse).

    ``failed``: |theta1| > pi/2 after the step (the body lies flat); the torso
    impulse m max(0, -ydot1) is taken where the rod crosses pi/2, interpolated
    within the step. ``stopped``: dtheta1 <= 0 after the step (and not failed).
    """
    nt, nd, nr = integrate(model, theta, dtheta, r, rdot, h)
    failed = jnp.abs(nt) > HALF_PI
    stopped = ~failed & (nd <= 0)
    frac = jnp.clip((HALF_PI - jnp.abs(theta)) / jnp.maximum(jnp.abs(nt) - jnp.abs(theta), 1e-12), 0.0, 1.0)
    ydot_a = com_velocity(theta, dtheta, r, rdot)[1]
    ydot_b = com_velocity(nt, nd, nr, rdot)[1]
    j_cross = model.mass * jnp.maximum(0.0, -(ydot_a + frac * (ydot_b - ydot_a)))
    return (nt, nd, nr), failed, stopped, j_cross


def free_phase(model: FallModel, state: FallState, delta, rdot):
    """Fall about the pivot for ``delta`` s at rod speed ``rdot``: floor(delta/dt) steps, then the rest.

    Returns (state at the end, stopped, failed, failure impulse). Stops at the
    first step with dtheta1 <= 0 (the fall is over) or |theta1| > pi/2 (the body
    lies flat; the torso impulse m max(0, -ydot1) is taken where the rod crosses
    pi/2, interpolated within the step). The returned state is frozen there.
    """
    dt = model.dt
    shape = jnp.broadcast_shapes(state.theta1.shape, jnp.shape(delta), jnp.shape(rdot))
    y0 = tuple(jnp.broadcast_to(x, shape) for x in (state.theta1, state.dtheta1, state.r1, state.t))
    zero = jnp.zeros(shape, y0[0].dtype)
    carry0 = (y0, y0[1] <= 0, jnp.zeros(shape, bool), zero)

    # Whole steps, then the remainder; a remainder below 1e-4 dt (float rounding) is dropped,
    # so that delta = k dt takes exactly k whole steps.
    n_whole = jnp.floor(delta / dt + 1e-4)
    rest = jnp.maximum(delta - n_whole * dt, 0.0)
    rest = jnp.where(rest > 1e-4 * dt, rest, 0.0)

    def step(carry, k):
        (theta, dtheta, r, t), stopped, failed, j_fail = carry
        h = jnp.where(k < n_whole, dt, jnp.where(k == n_whole, rest, 0.0))
        active = ~stopped & ~failed & (h > 0) & (k < model.n_substeps)
        (nt, nd, nr), now_failed, now_stopped, j_cross = advance(model, theta, dtheta, r, rdot, h)
        now_failed, now_stopped = active & now_failed, active & now_stopped
        y = tuple(jnp.where(active, new, old) for new, old in zip((nt, nd, nr, t + h), (theta, dtheta, r, t)))
        return y, stopped | now_stopped, failed | now_failed, jnp.where(now_failed, j_cross, j_fail)

    # Step k is a no-op once k passes an entry's steps (h = 0) or the entry has stopped or failed, so the loop
    # ends at the last step any entry needs, or when every entry is frozen: the same result as all n_substeps.
    n_steps = jnp.minimum(jnp.max(n_whole + (rest > 0)), model.n_substeps).astype(jnp.int32)

    def going(loop):
        k, (_, stopped, failed, _) = loop
        return (k < n_steps) & ~jnp.all(stopped | failed)

    def steps(loop):
        k, carry = loop
        for i in range(model.unroll):
            carry = step(carry, k + i)
        return k + model.unroll, carry

    _, ((theta, dtheta, r, t), stopped, failed, j_fail) = jax.lax.while_loop(going, steps, (jnp.int32(0), carry0))
    end = state.replace(c1=jnp.broadcast_to(state.c1, shape), theta1=theta, dtheta1=dtheta, r1=r,
                        dr1=jnp.broadcast_to(rdot, shape), t=t)
    return end, stopped, failed, j_fail


def fall_without_stopper(model: FallModel, state: FallState):
    """The body falls on about its pivot with no stopper and the rod locked.

    Energy conservation of the point mass gives the angular velocity when the rod
    lies flat, dtheta_f^2 = dtheta1^2 + 2 g cos(theta1) / r1, and the torso impulse
    j_fail = m r1 dtheta_f. A body behind its pivot (theta1 < 0) without the energy
    to pass the vertical rotates back instead: stopped, no impulse. A state with a
    non-finite theta1, dtheta1 or r1 has no fall: impulse NaN, not stopped.
    Returns (impulse, stopped).
    """
    g, th, w, r = model.gravity, state.theta1, state.dtheta1, state.r1
    safe_r = jnp.maximum(r, 1e-6)
    finite = jnp.isfinite(th) & jnp.isfinite(w) & jnp.isfinite(r)
    passes = (th >= 0) | (w**2 > 2 * g * (1 - jnp.cos(th)) / safe_r)
    stopped = finite & ((w <= 0) | ~passes)
    w_flat = jnp.sqrt(jnp.maximum(w**2 + 2 * g * jnp.cos(th) / safe_r, 0.0))
    return jnp.where(stopped, 0.0, jnp.where(finite, model.mass * r * w_flat, jnp.nan)), stopped


# ----------------------------------------------------------------------------- the stopper


def in_action_box(model: FallModel, c1, c2, action: Action):
    """Whether the action lies in the box of the edge c1 -> c2 (False for NaN)."""
    return ((action.theta2 >= model.theta2_lo[c1, c2]) & (action.theta2 <= model.theta2_hi[c1, c2])
            & in_motion_box(model, action.delta, action.rdot))


def in_motion_box(model: FallModel, delta, rdot):
    """Whether delta and rdot lie in their ranges (False for NaN)."""
    return (delta >= model.delta_min) & (delta <= model.delta_max) & (jnp.abs(rdot) <= model.rdot_max)


def action_box(model: FallModel, c1, c2):
    """(low, high), each (..., 3): the action box (theta2, delta, rdot) of the edge c1 -> c2."""
    lo, hi = model.theta2_lo[c1, c2], model.theta2_hi[c1, c2]
    ones = jnp.ones_like(lo)
    return (jnp.stack([lo, model.delta_min * ones, -model.rdot_max * ones], -1),
            jnp.stack([hi, model.delta_max * ones, model.rdot_max * ones], -1))


def _bin(x, lo, hi, n):
    """Bin index of x on [lo, hi) split in n (int32, clipped) and whether x is inside."""
    f = jnp.floor((x - lo) / (hi - lo) * n)
    inside = (f >= 0) & (f < n)
    return jnp.clip(jnp.nan_to_num(f), 0, n - 1).astype(jnp.int32), inside


def in_table(model: FallModel, c1, c2, r1, r2, theta2):
    """Whether (r1, r2, theta2) falls in an occupied cell of the edge's kinematic table.

    Each axis is binned on its own (unbroadcast) shape, then one flat gather.
    """
    _, n_r, _, n_t = model.occupancy.shape
    i, in_i = _bin(r1, model.table_lo[0], model.table_hi[0], n_r)
    j, in_j = _bin(r2, model.table_lo[1], model.table_hi[1], n_r)
    k, in_k = _bin(theta2, model.table_lo[2], model.table_hi[2], n_t)
    e = model.edge_index[c1, c2]
    flat = ((jnp.maximum(e, 0) * n_r + i) * n_r + j) * n_t + k
    return in_i & in_j & in_k & (e >= 0) & model.occupancy.reshape(-1)[flat]


def stopper_geometry(theta1, r1, theta2):
    """Stopper length r2 to the ground and horizontal tip offset x2 - x1 (m), and whether it hits.

    r2 = r1 cos(theta1) / -cos(theta1 + theta2), valid only if cos(theta1 + theta2) < 0 and r2 > 0.
    Also returns (sin, cos) of theta1 + theta2, by angle addition so that the
    sines and cosines are taken on the operands' own (unbroadcast) shapes.
    """
    s1, c1, s2, c2 = jnp.sin(theta1), jnp.cos(theta1), jnp.sin(theta2), jnp.cos(theta2)
    sin_phi, cos_phi = s1 * c2 + c1 * s2, c1 * c2 - s1 * s2
    y1 = r1 * c1
    hits = (cos_phi < -1e-6) & (y1 > 0)
    r2 = jnp.where(hits, y1 / -jnp.where(hits, cos_phi, -1.0), 0.0)
    return r2, r2 * sin_phi, hits & (r2 > 0), sin_phi, cos_phi


def impact(model: FallModel, theta1, dtheta1, r1, rdot, theta2):
    """Inelastic vertical impact at the stopper tip.

    ydot2- = rdot cos theta1 - r1 sin theta1 dtheta1 - (x2 - x1) dtheta1
    j      = -ydot2- / (1/m + (x2 - x1)^2 / I)
    theta1' = theta1 + theta2 - pi, dtheta1' = dtheta1 - (x2 - x1) j / I, r1' = r2,
    dr1' = post-impact COM velocity projected on the new rod (tip -> COM).
    Returns (j, ydot2-, theta1', dtheta1', r1', dr1', hits).
    """
    r2, dx, hits, sin_phi, cos_phi = stopper_geometry(theta1, r1, theta2)
    xdot1, ydot1 = com_velocity(theta1, dtheta1, r1, rdot)
    ydot2 = ydot1 - dx * dtheta1
    j = -ydot2 / (1.0 / model.mass + dx**2 / model.inertia)
    new_theta = wrap_once(theta1 + theta2 - jnp.pi)
    new_dtheta = dtheta1 - dx * j / model.inertia
    # The new rod points from the tip to the COM: direction -(sin phi, cos phi).
    new_dr = -(xdot1 * sin_phi + (ydot1 + j / model.mass) * cos_phi)
    return j, ydot2, new_theta, new_dtheta, r2, new_dr, hits


def phase(model: FallModel, state: FallState, c2, action: Action) -> tuple[FallState, Transition]:
    """One contact phase: fall for ``action.delta``, land stopper ``c2``, take the impulse.

    Feasibility: c1 -> c2 must be a graph edge, the action inside its box, the rod
    longer than min_rod_length throughout; at the impact the stopper must reach
    the ground, (r1, r2, theta2) lie in the kinematic table, theta2 be reachable in
    time, and the tip move down. An infeasible action is flagged (``reasons``) and
    scored as a fall with no stopper from ``state`` (``fall_without_stopper``).
    A state that already has dtheta1 <= 0 is stopped: the fall is over. A state
    outside the model's domain (``valid_state``: not finite, or c1 not a part) is
    flagged ``INVALID_STATE``: infeasible, done, neither stopped nor failed, and
    its impulse is NaN (never a score); a c2 that is not a part index is not an edge.
    """
    c1, c2 = state.c1, jnp.asarray(c2, jnp.int32)
    rdot = action.rdot
    valid = valid_state(model, state)
    # The free phase depends on (state, c2, delta, rdot) only, and runs on their broadcast shape: a
    # batch of theta2 candidates per delta (``filter_action``) shares one free phase.
    motion = (
        jnp.where(model.successors[c1, c2] & (c2 >= 0) & (c2 < model.n_parts), 0, NOT_AN_EDGE)
        | jnp.where(valid, 0, INVALID_STATE)
        | jnp.where(in_motion_box(model, action.delta, rdot), 0, OUT_OF_BOX)
        | jnp.where(state.r1 + jnp.minimum(rdot, 0.0) * action.delta >= model.min_rod_length, 0, ROD_COLLAPSE)
    )
    moves = motion == 0
    end, in_stopped, in_failed, j_in_fail = free_phase(model, state, jnp.where(moves, action.delta, 0.0),
                                                       jnp.where(moves, rdot, 0.0))
    a_priori = motion | jnp.where(in_action_box(model, c1, c2, action), 0, OUT_OF_BOX)
    ok = a_priori == 0

    j, ydot2, th, dth, r2, dr, hits = impact(model, end.theta1, end.dtheta1, end.r1, end.dr1, action.theta2)
    reachable = jnp.abs(wrap(action.theta2 - model.theta2_hat[c1, c2])) < (state.t + action.delta) * model.reach_rate
    at_impact = (
        jnp.where(hits, 0, NO_GROUND_HIT)
        | jnp.where(in_table(model, c1, c2, end.r1, r2, action.theta2), 0, NOT_IN_TABLE)
        | jnp.where(reachable, 0, UNREACHABLE)
        | jnp.where(ydot2 < 0, 0, NO_IMPACT)
    )
    reaches_impact = ok & ~in_stopped & ~in_failed
    reasons = (a_priori | jnp.where(reaches_impact, at_impact, 0)).astype(jnp.int32)
    feasible = reasons == 0
    j_free, free_stopped = fall_without_stopper(model, state)

    already = valid & (state.dtheta1 <= 0)
    landed = feasible & reaches_impact & ~already
    after_impact_stopped = dth <= 0
    stopped = already | (valid & jnp.where(feasible, in_stopped | (landed & after_impact_stopped), free_stopped))
    failed = valid & ~already & jnp.where(feasible, in_failed, ~free_stopped)
    impulse = jnp.where(already, 0.0, jnp.where(feasible, jnp.where(landed, j, jnp.where(in_failed, j_in_fail, 0.0)), j_free))
    impulse = jnp.where(valid, impulse, jnp.nan)
    done = stopped | failed | ~feasible

    landed_state = end.replace(c1=jnp.broadcast_to(c2, jnp.broadcast_shapes(jnp.shape(c2), end.c1.shape)),
                               theta1=th, dtheta1=dth, r1=r2, dr1=dr)
    pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(landed, x, y), a, b)  # noqa: E731
    next_state = pick(landed_state, jax.tree.map(lambda x, y: jnp.where(feasible & ~already, x, y), end, state))
    return next_state, Transition(impulse=impulse, landed=landed, done=done, stopped=stopped, failed=failed,
                                  feasible=feasible | already, reasons=jnp.where(already, 0, reasons))
