"""The DP planner of Ha & Liu (2015) as a vectorised grid search.

    V(s) = min_a max(j(s, a), V(f(s, a))),   V = 0 once the fall has stopped,

with the finite torso impulse of ``abstract.fall_without_stopper`` for a fall
with no feasible stopper (the simulator's rule, so DP and policy share one
scale). The action grid is the 2015 one: ``n_rdot`` rod speeds, ``n_theta2``
stopper angles over each edge's range, and delta at every integrator step until
the rod lies flat or stops (at most delta_max).

``search`` evaluates every action of the grid for a batch of states at once:
for each rod speed it integrates the phase step by step (a ``while_loop`` that
ends when every trajectory of the batch has stopped or lies flat) and at every
step lands every stopper of every successor, taking the cost-to-go of the next
state from the successor's value table (``ValueTables``; trilinear in theta1,
dtheta1, r1). The tables are filled by the same search over a state grid, one
sweep per contact in reverse topological order of the contact graph. Parts
without successors need no table: their value is the no-stopper fall in closed
form. Tables omit the reachability test, whose window depends on the time since
the fall began (the tables have no t axis); every search from a query state
applies it exactly. A plan is scored by replaying it in the simulator.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.config import DPConfig
from fallmace.infra import sharding
from fallmace.model.abstract import (
    HALF_PI,
    Action,
    FallModel,
    FallState,
    advance,
    fall_without_stopper,
    impact,
    in_table,
    phase,
    wrap,
)
from fallmace.model.robot import topological_order

# How a searched action ends the phase (``SearchResult.kind``).
LAND, STOP, FAIL, NO_STOPPER = 0, 1, 2, 3


@struct.dataclass
class ValueTables:
    """Cost-to-go V_c(theta1, dtheta1, r1) of every part on a state grid (max impulse, N s)."""

    values: jax.Array
    """(P, n_theta1, n_dtheta1, n_r1); rows of parts without a table are unused."""
    terminal: jax.Array
    """(P,) bool: the part has no successors; its value is the no-stopper fall in closed form."""
    r_lo: jax.Array
    r_hi: jax.Array
    dtheta1_max: jax.Array


@struct.dataclass
class SearchResult:
    value: jax.Array
    """(B,) best value: max impulse of the rest of the fall, cost-to-go from the tables (N s)."""
    part: jax.Array
    """(B,) int32 next body part c2 of the best action (-1 for NO_STOPPER)."""
    action: Action
    """(B,) best action (theta2, delta, rdot)."""
    kind: jax.Array
    """(B,) int32: LAND, STOP (the body rotates back in the phase), FAIL (lies flat in it) or NO_STOPPER."""


def grid_axes(config: DPConfig, r_lo: float, r_hi: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The state grid: theta1 (rad), dtheta1 (rad/s, quadratic spacing), r1 (m)."""
    theta1 = np.linspace(-HALF_PI, HALF_PI, config.n_theta1)
    dtheta1 = config.dtheta1_max * np.linspace(0.0, 1.0, config.n_dtheta1) ** 2
    r1 = np.linspace(r_lo, r_hi, config.n_r1)
    return theta1, dtheta1, r1


def _trilinear(flat, dims, lead, tail, tail_index, tables: ValueTables, theta1, dtheta1, r1):
    """Trilinear interpolation in (theta1, sqrt(dtheta1), r1) of ``flat`` laid out as (lead, *dims, tail).

    Coordinates outside the axes are clamped to them (dtheta1 above dtheta1_max included).
    """
    n_th, n_w, n_r = dims
    f = (jnp.clip((theta1 + HALF_PI) / jnp.pi, 0.0, 1.0) * (n_th - 1),
         jnp.sqrt(jnp.clip(dtheta1 / tables.dtheta1_max, 0.0, 1.0)) * (n_w - 1),
         jnp.clip((r1 - tables.r_lo) / (tables.r_hi - tables.r_lo), 0.0, 1.0) * (n_r - 1))
    i = [jnp.clip(jnp.floor(x), 0, n - 2).astype(jnp.int32) for x, n in zip(f, dims)]
    w = [x - ii for x, ii in zip(f, i)]
    base = (((lead * n_th + i[0]) * n_w + i[1]) * n_r + i[2]) * tail + tail_index
    v = 0.0
    for a in (0, 1):
        for b in (0, 1):
            for d in (0, 1):
                weight = (w[0] if a else 1 - w[0]) * (w[1] if b else 1 - w[1]) * (w[2] if d else 1 - w[2])
                v = v + weight * flat[base + ((a * n_w + b) * n_r + d) * tail]
    return v


def lookup(model: FallModel, tables: ValueTables, c, theta1, dtheta1, r1):
    """V_c at arbitrary states (any common batch shape): 0 if stopped, closed form for terminal parts."""
    v = _trilinear(tables.values.reshape(-1), tables.values.shape[1:], c, 1, 0, tables, theta1, dtheta1, r1)
    state = FallState(c1=c, theta1=theta1, dtheta1=dtheta1, r1=r1, dr1=jnp.zeros_like(r1), t=jnp.zeros_like(r1))
    v = jnp.where(tables.terminal[c], fall_without_stopper(model, state)[0], v)
    return jnp.where(dtheta1 <= 0, 0.0, v)


def successor_lists(successors: np.ndarray) -> np.ndarray:
    """(P, S) int32: each part's successors, padded with -1 (S = largest out-degree, at least 1)."""
    width = max(1, int(successors.sum(1).max()))
    out = np.full((len(successors), width), -1, np.int32)
    for c in range(len(successors)):
        nz = np.flatnonzero(successors[c])
        out[c, : len(nz)] = nz
    return out


@struct.dataclass
class Stoppers:
    """The stopper grid of a (B,) batch: S candidate parts x T angles each."""

    c1: jax.Array
    """(B,) current contact."""
    c2: jax.Array
    """(B, S) candidate stoppers (0 where padded)."""
    valid: jax.Array
    """(B, S) the candidate exists."""
    theta2: jax.Array
    """(B, S, T) stopper angles, evenly over each edge's range (rad)."""
    reach_gap: jax.Array
    """(B, S, T) |theta2 - theta2_hat| (rad), for the reachability test."""


def stopper_grid(model: FallModel, c1, succ, n_theta2: int) -> Stoppers:
    valid = succ >= 0
    c2 = jnp.maximum(succ, 0)
    lo, hi = model.theta2_lo[c1[:, None], c2], model.theta2_hi[c1[:, None], c2]
    theta2 = lo[..., None] + jnp.linspace(0.0, 1.0, n_theta2) * (hi - lo)[..., None]
    gap = jnp.abs(wrap(theta2 - model.theta2_hat[c1[:, None], c2][..., None]))
    return Stoppers(c1=c1, c2=c2, valid=valid, theta2=theta2, reach_gap=gap)


def landing_values(model: FallModel, tables: ValueTables, st: Stoppers, theta1, dtheta1, r1, rdot, reach_time=None):
    """max(j, V_c2(next)) of landing every stopper now, inf where infeasible: (B, R, S, T).

    theta1, dtheta1, r1, rdot are (B, R) impact states; ``reach_time`` (B, 1) is
    t + delta for the reachability test, or None to skip it.
    """
    e = lambda x: x[:, :, None, None]  # (B, R) -> (B, R, 1, 1)  # noqa: E731
    q = lambda x: x[:, None, :, :]  # (B, S, T) -> (B, 1, S, T)  # noqa: E731
    j, ydot2, th2, w2, r2, _, hits = impact(model, e(theta1), e(dtheta1), e(r1), e(rdot), q(st.theta2))
    ok = q(st.valid[..., None]) & hits & (ydot2 < 0)
    ok = ok & in_table(model, st.c1[:, None, None, None], q(st.c2[..., None]), e(r1), r2, q(st.theta2))
    if reach_time is not None:
        ok = ok & (q(st.reach_gap) < reach_time[:, :, None, None] * model.reach_rate)
    return jnp.where(ok, jnp.maximum(j, lookup(model, tables, q(st.c2[..., None]), th2, w2, r2)), jnp.inf)


def _trajectory_search(model: FallModel, state: FallState, can_stop, n_rdot: int, land):
    """Walk every rod speed's phase step by step, keeping each state's best option.

    ``land(k, delta, theta1, dtheta1, r1, rdots)`` gives the (B, R, S, T) values of
    landing at step k (inf where infeasible). Options: land; rotate back in the
    phase (0); lie flat in it (the crossing's torso impulse); or no stopper at all
    (``fall_without_stopper`` of the state). Returns the best value and the indices
    (k, r, s, t) and kind of the option that gives it. The loop ends when every
    trajectory of the batch has stopped, lies flat, or found a zero value.
    """
    dt, n_delta = model.dt, model.n_substeps - 1  # delta = k dt, k = 1 .. n_delta
    rdots = jnp.linspace(-1.0, 1.0, n_rdot) * model.rdot_max
    B = state.c1.shape[0]
    j_free, _ = fall_without_stopper(model, state)
    start_stopped = state.dtheta1 <= 0
    zero_i = jnp.zeros(B, jnp.int32)
    best = dict(value=jnp.where(start_stopped, 0.0, j_free), k=zero_i, r=zero_i, s=zero_i, t=zero_i,
                kind=jnp.where(start_stopped, STOP, NO_STOPPER).astype(jnp.int32))
    shape = (B, n_rdot)
    y0 = tuple(jnp.broadcast_to(x[:, None], shape) for x in (state.theta1, state.dtheta1, state.r1))
    alive0 = jnp.broadcast_to((~start_stopped)[:, None], shape)

    def consider(best, value, k, r, s, t, kind):
        better = value < best["value"]
        new = dict(value=value, k=jnp.broadcast_to(k, (B,)), r=r.astype(jnp.int32), s=s.astype(jnp.int32),
                   t=t.astype(jnp.int32), kind=jnp.full((B,), kind, jnp.int32))
        return {key: jnp.where(better, new[key], best[key]) for key in best}

    def body(carry):
        k, y, alive, best = carry
        k = k + 1
        delta = k * dt
        (nt, nd, nr), failed, stopped, j_cross = advance(model, *y, rdots, dt)
        rod_ok = state.r1[:, None] + jnp.minimum(rdots, 0.0) * delta >= model.min_rod_length
        acts = alive & rod_ok & can_stop[:, None]
        stop = jnp.where(acts & stopped, 0.0, jnp.inf)
        best = consider(best, stop.min(1), k, jnp.argmin(stop, 1), zero_i, zero_i, STOP)
        fail = jnp.where(acts & failed, j_cross, jnp.inf)
        best = consider(best, fail.min(1), k, jnp.argmin(fail, 1), zero_i, zero_i, FAIL)
        q = land(k, delta, nt, nd, nr, rdots)
        q = jnp.where((acts & ~failed & ~stopped)[:, :, None, None], q, jnp.inf)
        flat = jax.lax.optimization_barrier(q.reshape(B, -1))  # materialise once: min and argmin read it
        idx = jnp.argmin(flat, 1)
        r_i, s_i, t_i = jnp.unravel_index(idx, q.shape[1:])
        best = consider(best, jnp.take_along_axis(flat, idx[:, None], 1)[:, 0], k, r_i, s_i, t_i, LAND)
        alive = alive & ~failed & ~stopped & (best["value"] > 0)[:, None]
        y = tuple(jnp.where(alive, new, old) for new, old in zip((nt, nd, nr), y))
        return k, y, alive, best

    def cond(carry):
        k, _, alive, _ = carry
        return (k < n_delta) & alive.any()

    _, _, _, best = jax.lax.while_loop(cond, body, (jnp.int32(0), y0, alive0, best))
    return best, rdots


def search(model: FallModel, tables: ValueTables, state: FallState, succ, config: DPConfig, reach: bool = True) -> SearchResult:
    """Best grid action of each state of a (B,) batch; ``succ`` (B, S) lists its candidate stoppers (-1 pads).

    The first level is exact on the grid: every action is simulated from the
    query state itself; only the cost-to-go after the impact is interpolated.
    ``reach`` applies the reachability test (off when filling t-free tables).

    The stopper grid and the landing are written out here rather than taken from
    ``stopper_grid``/``landing_values`` and ``_trajectory_search``: that shared
    form gives the same results but compiles to 1.6-6x slower CPU code (measured
    with a batch of 512 N0 states).
    """
    dt = model.dt
    n_delta = model.n_substeps - 1  # delta = k dt, k = 1 .. n_delta
    rdots = jnp.linspace(-1.0, 1.0, config.n_rdot) * model.rdot_max  # (R,)
    u = jnp.linspace(0.0, 1.0, config.n_theta2)  # (T,)
    c1 = state.c1
    valid = succ >= 0  # (B, S)
    c2 = jnp.maximum(succ, 0)
    lo, hi = model.theta2_lo[c1[:, None], c2], model.theta2_hi[c1[:, None], c2]
    theta2 = lo[..., None] + u * (hi - lo)[..., None]  # (B, S, T)
    hat = model.theta2_hat[c1[:, None], c2][..., None]  # (B, S, 1)
    reach_gap = jnp.abs(wrap(theta2 - hat))  # (B, S, T)
    any_succ = valid.any(1)
    B = c1.shape[0]

    j_free, _ = fall_without_stopper(model, state)
    start_stopped = state.dtheta1 <= 0
    zero_i = jnp.zeros(B, jnp.int32)
    best = dict(value=jnp.where(start_stopped, 0.0, j_free), k=zero_i, r=zero_i, s=zero_i, t=zero_i,
                kind=jnp.where(start_stopped, STOP, NO_STOPPER).astype(jnp.int32))
    shape = (B, config.n_rdot)
    y0 = tuple(jnp.broadcast_to(x[:, None], shape) for x in (state.theta1, state.dtheta1, state.r1))
    alive0 = jnp.broadcast_to((~start_stopped)[:, None], shape)
    bcast = lambda x: x[:, None, :, :]  # (B, S, T) -> (B, 1, S, T)  # noqa: E731

    def consider(best, value, k, r, s, t, kind, better):
        better = better & (value < best["value"])
        new = dict(value=value, k=jnp.broadcast_to(k, (B,)).astype(jnp.int32), r=r, s=s, t=t,
                   kind=jnp.full((B,), kind, jnp.int32))
        return {key: jnp.where(better, new[key], best[key]) for key in best}

    def body(carry):
        k, y, alive, best = carry
        k = k + 1
        delta = k * dt
        (nt, nd, nr), failed, stopped, j_cross = advance(model, *y, rdots, dt)
        rod_ok = state.r1[:, None] + jnp.minimum(rdots, 0.0) * delta >= model.min_rod_length  # (B, R)
        can_act = alive & rod_ok & any_succ[:, None]
        # Stopping or lying flat within the phase, for each rod speed.
        stop_here = can_act & stopped
        best = consider(best, jnp.zeros(B), k, jnp.argmax(stop_here, 1).astype(jnp.int32), zero_i, zero_i, STOP, stop_here.any(1))
        fail_q = jnp.where(can_act & failed, j_cross, jnp.inf)
        best = consider(best, fail_q.min(1), k, jnp.argmin(fail_q, 1).astype(jnp.int32), zero_i, zero_i, FAIL, True)
        # Land every stopper at this step.
        lands = can_act & ~failed & ~stopped
        e = lambda x: x[:, :, None, None]  # (B, R) -> (B, R, 1, 1)  # noqa: E731
        j, ydot2, th2, w2, r2, _, hits = impact(model, e(nt), e(nd), e(nr), e(jnp.broadcast_to(rdots, shape)), bcast(theta2))
        ok = e(lands) & bcast(valid[..., None]) & hits & (ydot2 < 0)
        ok = ok & in_table(model, c1[:, None, None, None], bcast(c2[..., None]), e(nr), r2, bcast(theta2))
        if reach:
            ok = ok & (bcast(reach_gap) < (state.t[:, None, None, None] + delta) * model.reach_rate)
        q = jnp.where(ok, jnp.maximum(j, lookup(model, tables, bcast(c2[..., None]), th2, w2, r2)), jnp.inf)
        flat = q.reshape(B, -1)
        idx = jnp.argmin(flat, 1)
        r_i, s_i, t_i = jnp.unravel_index(idx, q.shape[1:])
        best = consider(best, flat.min(1), k, r_i.astype(jnp.int32), s_i.astype(jnp.int32), t_i.astype(jnp.int32), LAND, True)
        alive = alive & ~failed & ~stopped & (best["value"] > 0)[:, None]
        y = tuple(jnp.where(alive, new, old) for new, old in zip((nt, nd, nr), y))
        return k, y, alive, best

    def cond(carry):
        k, _, alive, _ = carry
        return (k < n_delta) & alive.any()

    _, _, _, best = jax.lax.while_loop(cond, body, (jnp.int32(0), y0, alive0, best))
    rows = jnp.arange(B)
    part = jnp.where(best["kind"] == NO_STOPPER, -1, c2[rows, best["s"]])
    action = Action(theta2=theta2[rows, best["s"], best["t"]], delta=best["k"] * dt, rdot=rdots[best["r"]])
    return SearchResult(value=best["value"], part=part.astype(jnp.int32), action=action, kind=best["kind"])


def _landing_table(model, tables, c1, succ, grid_states: FallState, config: DPConfig):
    """W_c1 on grid states: the best landing value at each (theta1, dtheta1, r1) and rod speed, (G, R)."""
    st = stopper_grid(model, c1, succ, config.n_theta2)
    shape = (c1.shape[0], config.n_rdot)
    rdot = jnp.broadcast_to(jnp.linspace(-1.0, 1.0, config.n_rdot) * model.rdot_max, shape)
    y = [jnp.broadcast_to(x[:, None], shape) for x in (grid_states.theta1, grid_states.dtheta1, grid_states.r1)]
    q = landing_values(model, tables, st, *y, rdot)
    return jnp.minimum(q.min((2, 3)), W_INFEASIBLE)


def _sweep(model, tables, landing_flat, grid_shape, state: FallState, can_stop, config: DPConfig):
    """V on grid states from the landing table: the trajectory search with W looked up at each step."""
    n_r = config.n_rdot
    r_index = jnp.arange(n_r)

    def land(k, delta, theta1, dtheta1, r1, rdots):
        w = _trilinear(landing_flat, grid_shape, 0, n_r, r_index, tables, theta1, dtheta1, r1)
        return jnp.where(w < W_FEASIBLE, w, jnp.inf)[:, :, None, None]

    best, _ = _trajectory_search(model, state, can_stop, n_r, land)
    return best["value"]


W_INFEASIBLE = 1e3  # landing-table entry of an impact state with no feasible stopper (N s)
W_FEASIBLE = 50.0  # interpolated landing values above this count as infeasible


@functools.partial(jax.jit, static_argnames=("config",))
def search_and_step(model, tables, state, succ_lists, config):
    """``search`` a batch, then simulate the chosen action: (SearchResult, next FallState, Transition)."""
    res = search(model, tables, state, succ_lists[state.c1], config)
    nxt, tr = phase(model, state, jnp.maximum(res.part, 0), res.action)
    return res, nxt, tr


def map_batches(fn, state: FallState, batch: int, mesh=None):
    """Apply ``fn`` to chunks of a (N,) host-side state batch and concatenate the (N, ...) results.

    Chunks have ``batch`` rows; a smaller remainder is padded (with copies of its
    first row) to the next of 1, 8, 64, ... below ``batch``, so that few shapes
    compile. Each chunk is laid batch-sharded over ``mesh`` (default: all of this
    process's devices), its size rounded up to a multiple of the device count;
    the padding is dropped from the results.
    """
    mesh = sharding.make_mesh() if mesh is None else mesh
    n = int(np.shape(state.theta1)[0])
    sizes = sorted({sharding.padded_size(b, mesh) for b in (1, 8, 64, 512) if b < batch} | {sharding.padded_size(batch, mesh)})
    outs = []
    for start in range(0, n, batch):
        chunk = jax.tree.map(lambda x: np.asarray(x)[start : start + batch], state)
        m = int(chunk.theta1.shape[0])
        size = next(b for b in sizes if b >= m)
        out = fn(jax.device_put(sharding.pad_batch(chunk, size), sharding.batch_sharding(mesh)))
        outs.append(jax.tree.map(lambda x: np.asarray(x)[:m], out))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *outs)


SEARCH_BYTES_PER_CANDIDATE = 128
"""Working memory of the search per (state, rod speed, stopper, angle) candidate (bytes): ~32 float32 temporaries."""


def memory_bytes(n_parts: int, max_successors: int, config: DPConfig) -> tuple[int, int]:
    """(host, device) peak memory of ``build_value_tables`` and of planning (bytes, an estimate). The host holds the
    grid states, the value tables and a landing table (G, n_rdot); the device the value and landing tables and one
    batch's search over ``batch`` x ``n_rdot`` x successors x ``n_theta2`` candidates."""
    grid = config.n_theta1 * config.n_dtheta1 * config.n_r1
    tables = 4 * n_parts * grid
    landing = 4 * grid * config.n_rdot
    host = tables + landing + grid * 4 * (3 + 6)
    search = SEARCH_BYTES_PER_CANDIDATE * config.batch * config.n_rdot * max(max_successors, 1) * config.n_theta2
    return host, tables + landing + search


def build_value_tables(model: FallModel, successors: np.ndarray, config: DPConfig, r_lo: float, r_hi: float,
                       progress=None, mesh=None) -> ValueTables:
    """Fill the value tables, one sweep per contact in reverse topological order.

    For each contact c1 with a table: first its landing table W_c1 (the best
    stopper landing at each grid state and rod speed, exact at the grid points),
    then V_c1 at each grid state: the best over rod speeds and phase durations of
    landing (W_c1 interpolated along the exactly integrated phase), rotating back,
    lying flat, or falling with no stopper. ``progress(part, done, total)`` is
    called after each contact. The grid states are sharded over ``mesh`` (``map_batches``).
    """
    mesh = sharding.make_mesh() if mesh is None else mesh
    n = len(successors)
    order = topological_order(successors)
    if order is None:
        raise ValueError("the contact graph has a cycle; the DP needs an acyclic graph")
    terminal = ~successors.any(1)
    needed = successors.any(0) & ~terminal  # a successor of something, with successors of its own
    axes = grid_axes(config, r_lo, r_hi)
    grid_shape = tuple(len(a) for a in axes)
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    values = np.zeros((n, *grid_shape), np.float32)
    succ_lists = successor_lists(successors)
    zeros = np.zeros(len(grid), np.float32)
    total = int(needed.sum())
    for done, c in enumerate([c for c in reversed(order) if needed[c]]):
        tables = make_value_tables(values, terminal, config, r_lo, r_hi)
        states = FallState(c1=np.full(len(grid), c, np.int32), theta1=grid[:, 0], dtheta1=grid[:, 1], r1=grid[:, 2],
                           dr1=zeros, t=zeros)
        width = int(successors[c].sum())
        succ = jnp.asarray(np.broadcast_to(succ_lists[c, :width], (sharding.padded_size(config.batch, mesh), width)))
        if config.table_method == "exact":
            v = map_batches(lambda s: _search_jit(model, tables, s, succ[: len(s.c1)], config).value, states, config.batch, mesh)
        else:
            landing = map_batches(lambda s: _landing_jit(model, tables, s.c1, succ[: len(s.c1)], s, config), states,
                                  config.batch, mesh)
            landing_flat = jnp.asarray(landing.reshape(-1))
            v = map_batches(lambda s: _sweep_jit(model, tables, landing_flat, grid_shape, s, config), states, config.batch, mesh)
        values[c] = v.reshape(grid_shape)
        if progress is not None:
            progress(c, done + 1, total)
    return make_value_tables(values, terminal, config, r_lo, r_hi)


def make_value_tables(values: np.ndarray, terminal: np.ndarray, config: DPConfig, r_lo: float, r_hi: float) -> ValueTables:
    return ValueTables(values=jnp.asarray(values), terminal=jnp.asarray(terminal), r_lo=jnp.float32(r_lo),
                       r_hi=jnp.float32(r_hi), dtheta1_max=jnp.float32(config.dtheta1_max))


@functools.partial(jax.jit, static_argnames=("config",))
def _landing_jit(model, tables, c1, succ, states, config):
    return _landing_table(model, tables, c1, succ, states, config)


@functools.partial(jax.jit, static_argnames=("grid_shape", "config"))
def _sweep_jit(model, tables, landing_flat, grid_shape, states, config):
    return _sweep(model, tables, landing_flat, grid_shape, states, jnp.ones(states.c1.shape, bool), config)


@functools.partial(jax.jit, static_argnames=("config",))
def _search_jit(model, tables, state, succ, config):
    """Table filling: a search without the reachability test (the tables have no t axis)."""
    return search(model, tables, state, succ, config, reach=False)


@struct.dataclass
class Plan:
    """DP plans of a (B,) batch: K contacts each (K = the graph's longest path), time-major like every record
    (``fall.replay(model, state, plan.parts, planner.plan_actions(plan))`` replays it)."""

    parts: jax.Array
    """(K, B) int32 next body parts; -1 after the plan's end."""
    actions: Action
    """(K, B) actions (theta2, delta, rdot); zeros after the end."""
    kinds: jax.Array
    """(K, B) int32 how each searched action ends its phase (LAND, STOP, FAIL, NO_STOPPER); -1 after the end."""
    search_values: jax.Array
    """(B,) the first level's value (cost-to-go from the tables)."""


def longest_path(successors: np.ndarray) -> int:
    """Edges on the longest path of the acyclic contact graph (the most impacts of a fall)."""
    order = topological_order(successors)
    length = np.zeros(len(successors), int)
    for c in reversed(order):
        nz = np.flatnonzero(successors[c])
        length[c] = 1 + length[nz].max() if len(nz) else 0
    return int(length.max())
