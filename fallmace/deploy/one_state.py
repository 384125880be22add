"""The action filter and the rescue search of one state: a robot's query without numpy's per-call cost.

``ActionFilter.filter`` evaluates the whole candidate grid (``n_delta x n_theta2``
actions around the network's) with numpy; for one state each numpy call costs a
few microseconds whatever its size, and the grid takes some sixty of them.
``OneStateFilter`` gives the same answer from the other end: the nearest
feasible candidate (least distance to the action, ties by grid index, as
``argmin`` breaks them), searched row by row in order of the delta distance and
each row's columns in order of the theta2 distance, until no candidate left can
be nearer; a delta row's free phase and a theta2 column's terms are computed
only when a candidate first needs them, and a row with no feasible column is
passed at once. The arithmetic is ``ActionFilter.outcome``'s, operation for
operation, in Python floats (IEEE float64 as numpy's), so the two agree but for
the rare candidate within rounding of a table cell's edge (``tests/test_query.py``).

``OneStateRescue`` is the fallback's rescue search (``ActionFilter.landing`` on
every successor's whole box) of one state: each rod speed's free phase one
trajectory in Python floats, the stopper geometry in numpy on the candidates
that can be safe only; the same arithmetic, so the same answer
(``tests/test_query_tail.py``).
"""

from __future__ import annotations

import math

import numpy as np

from fallmace.infra.export_format import offsets

HALF_PI = math.pi / 2
TWO_PI = 2 * math.pi


class OneStateFilter:
    """``ActionFilter.filter`` for one state: ``filter(c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot)``."""

    def __init__(self, f):
        """``f``: the ``action_filter.ActionFilter`` whose arrays and settings this search reads."""
        self.f = f
        self.off_t = [float(o) for o in offsets(f.n_theta2, f.window)]
        self.off_d = [float(o) for o in offsets(f.n_delta, f.window)]
        self.successors = f.successors.tolist()
        self.theta2_lo, self.theta2_hi = f.theta2_lo.astype(np.float64).tolist(), f.theta2_hi.astype(np.float64).tolist()
        # Spans in the arrays' own dtype, as numpy computes them there (float32 for an export's tables).
        self.theta2_span = np.maximum(f.theta2_hi - f.theta2_lo, 1e-12).astype(np.float64).tolist()
        self.theta2_hat, self.edge_index = f.theta2_hat.astype(np.float64).tolist(), f.edge_index.tolist()
        self.table = [(float(lo), float(hi - lo)) for lo, hi in zip(f.table_lo, f.table_hi)]
        """(lo, hi - lo) of the kinematic table's axes r1, r2, theta2."""
        _, self.n_r, _, self.n_t = f.occupancy.shape
        self.cells = f.occupancy.astype(np.uint8).tobytes()
        """The occupancy table (edge, r1, r2, theta2) flat, one byte a cell: indexing it costs no numpy call."""
        self.delta_min, self.delta_max = float(f.delta_min), float(f.delta_max)
        self.rdot_max, self.min_rod, self.reach_rate = float(f.rdot_max), float(f.min_rod_length), float(f.reach_rate)
        self.gravity, self.dt, self.n_substeps = float(f.gravity), float(f.dt), int(f.n_substeps)
        self._last: _Trajectory | None = None

    def trajectory(self, theta: float, dtheta: float, r: float, rdot: float) -> _Trajectory:
        """The free phase's trajectory of the state at rod speed ``rdot``: the last one asked for where it is the
        same (the query's refinement reads the filter's on from where the filter left it), else a new one."""
        last = self._last
        if last is not None and last.rdot == rdot and last.states[0] == (theta, dtheta, r):
            return last
        self._last = _Trajectory(self, theta, dtheta, r, rdot)
        return self._last

    def _step(self, theta, dtheta, r, rdot, h):
        """One integrator step of length h (``ActionFilter._integrate``)."""
        g = self.gravity
        if self.f.integrator == "euler":
            return theta + h * dtheta, dtheta + h * ((g * math.sin(theta) - 2.0 * rdot * dtheta) / r), r + h * rdot
        return tuple(float(v) for v in self.f._integrate((theta, dtheta, r), rdot, h))

    def filter(self, c1: int, theta1: float, dtheta1: float, r1: float, t: float, c2: int, a_t: float, a_d: float,
               a_r: float) -> tuple[float, float, bool]:
        """The nearest feasible (theta2, delta) to the action (a_t, a_d, a_r) for contact c2, and whether it is safe
        (feasible and not lying flat before the stopper lands); (a_t, a_d, False) where no candidate is feasible."""
        lo_t, hi_t = self.theta2_lo[c1][c2], self.theta2_hi[c1][c2]
        span_t, span_d = self.theta2_span[c1][c2], self.delta_max - self.delta_min
        theta2 = [min(max(a_t + o * span_t, lo_t), hi_t) for o in self.off_t]
        delta = [min(max(a_d + o * span_d, self.delta_min), self.delta_max) for o in self.off_d]
        u = [((x - a_t) / span_t) ** 2 for x in theta2]
        w = [((x - a_d) / span_d) ** 2 for x in delta]
        n_t, over = len(theta2), dtheta1 <= 0  # over: the fall is already over, every candidate feasible and safe
        rows: dict[int, tuple] = {}  # the rows that may hold a feasible candidate
        cols: dict[int, tuple | None] = {}
        traj = self.trajectory(theta1, dtheta1, r1, a_r if abs(a_r) <= self.rdot_max else 0.0)
        moving = self.successors[c1][c2] and abs(a_r) <= self.rdot_max
        e, hat = self.edge_index[c1][c2], self.theta2_hat[c1][c2]
        # The nearest feasible candidate: the least (w[d] + u[j], grid index d n_t + j). Rows in order of w, each
        # row's columns in order of u; a rounded sum never falls below either term, so a row whose w exceeds the best
        # distance, or the rest of a row past it, holds no better candidate, and a row with no feasible column is
        # passed at once.
        by_u = sorted(range(n_t), key=u.__getitem__)
        n_r, cells, (lo_r2, span_r2) = self.n_r, self.cells, self.table[1]
        best, best_k = math.inf, -1
        for d in sorted(range(len(delta)), key=w.__getitem__):
            wd = w[d]
            if wd > best:
                break
            ends = over  # every column of the row is feasible: the fall is over, or it stops or fails in the free phase
            if not over:
                dd = delta[d]
                moves = (moving and self.delta_min <= dd <= self.delta_max and r1 + min(a_r, 0.0) * dd >= self.min_rod)
                row = self._row(traj, dd, a_r, t) if moves else None
                # a row that neither stops nor fails lands nowhere without an edge, a COM above ground, a table cell
                if row is None or not (row[0] or (e >= 0 and row[4] > 0 and row[9] >= 0)):
                    continue
                rows[d] = row
                ends, _, sin_t, cos_t, y1, ydot1, dtheta, _, reach, i_r1 = row
                cell_r1 = (e * n_r + i_r1) * n_r
            for j in by_u:
                dist = wd + u[j]
                if dist > best:
                    break
                k = d * n_t + j
                if dist == best and k > best_k:
                    continue
                if not over:
                    if j not in cols:
                        x = theta2[j]
                        wrapped = math.pi - (math.pi - (x - hat)) % TWO_PI
                        cols[j] = ((math.sin(x), math.cos(x), abs(wrapped), self._index(x, 2, self.n_t))
                                   if lo_t <= x <= hi_t else None)
                    col = cols[j]
                    if col is None:
                        continue
                    if not ends:  # feasible where the stopper lands (ActionFilter.outcome's at_impact), inline:
                        sin_2, cos_2, wrapped, i_t = col  # in reach, in the table, moving down
                        if not (wrapped < reach and i_t >= 0):
                            continue
                        phi_c = cos_t * cos_2 - sin_t * sin_2
                        if not phi_c < -1e-6:
                            continue
                        r2 = y1 / -phi_c
                        cell_r2 = (r2 - lo_r2) / span_r2 * n_r  # _index(r2, 1, n_r), tested first: most fail here
                        if not (r2 > 0 and 0 <= cell_r2 < n_r):
                            continue
                        if not ydot1 - r2 * (sin_t * cos_2 + cos_t * sin_2) * dtheta < 0:
                            continue
                        if cells[(cell_r1 + int(cell_r2)) * self.n_t + i_t] != 1:
                            continue
                best, best_k = dist, k
        if best_k >= 0:
            d, j = divmod(best_k, n_t)
            return theta2[j], delta[d], over or not rows[d][1]
        return a_t, a_d, False

    def free_end(self, traj, delta: float):
        """(theta, dtheta, r, stopped, failed) after the free phase of ``delta`` s: its whole steps read off the
        trajectory, then the remainder step (``ActionFilter.free_phase``)."""
        n_whole = min(math.floor(delta / self.dt + 1e-4), self.n_substeps)
        rest = max(delta - n_whole * self.dt, 0.0)
        rest = rest if rest > 1e-4 * self.dt else 0.0
        theta, dtheta, r, stopped, failed = traj.at(n_whole)
        if not (stopped or failed) and rest > 0:
            theta, dtheta, r = self._step(theta, dtheta, r, traj.rdot, rest)
            failed = abs(theta) > HALF_PI
            stopped = not failed and dtheta <= 0
        return theta, dtheta, r, stopped, failed

    def _row(self, traj, delta: float, rdot: float, t: float):
        """A delta candidate's free phase: (stopped or failed, failed, theta, dtheta, r, reach bound, r1 index) ."""
        theta, dtheta, r, stopped, failed = self.free_end(traj, delta)
        sin_t, cos_t = math.sin(theta), math.cos(theta)
        y1 = r * cos_t
        ydot1 = rdot * cos_t - r * sin_t * dtheta
        return (stopped or failed, failed, sin_t, cos_t, y1, ydot1, dtheta, r, (t + delta) * self.reach_rate,
                self._index(r, 0, self.n_r))

    def _index(self, x: float, axis: int, n: int) -> int:
        """The kinematic table's cell of x along ``axis`` (0: r1, 1: r2, 2: theta2), -1 outside."""
        lo, span = self.table[axis]
        f = math.floor((x - lo) / span * n) if math.isfinite(x) else -1
        return f if 0 <= f < n else -1


class _Trajectory:
    """The free phase's whole-step states of one state, integrated on demand and frozen at the first stop or
    failure (``ActionFilter._scalar_trajectory``)."""

    def __init__(self, search: OneStateFilter, theta: float, dtheta: float, r: float, rdot: float):
        self.search, self.rdot = search, rdot
        self.states = [(theta, dtheta, r)]
        self.stopped, self.failed = dtheta <= 0, False

    def at(self, n: int):
        """(theta, dtheta, r, stopped, failed) after n whole steps."""
        s = self.states
        if len(s) <= n and not (self.stopped or self.failed):
            search, rdot = self.search, self.rdot
            g, dt, euler, sin, append = search.gravity, search.dt, search.f.integrator == "euler", math.sin, s.append
            two_rdot, step_r = 2.0 * rdot, dt * rdot  # the step's own first products
            theta, dtheta, r = s[-1]
            for _ in range(n + 1 - len(s)):
                if euler:  # inline: the step's arithmetic of OneStateFilter._step
                    theta, dtheta, r = theta + dt * dtheta, dtheta + dt * ((g * sin(theta) - two_rdot * dtheta) / r), r + step_r
                else:
                    theta, dtheta, r = search._step(theta, dtheta, r, rdot, dt)
                append((theta, dtheta, r))
                if theta > HALF_PI or theta < -HALF_PI or dtheta <= 0:
                    self.failed = abs(theta) > HALF_PI
                    self.stopped = not self.failed
                    break
        if n < len(s) - 1:  # before the last integrated step: still falling
            return (*s[n], False, False)
        return (*s[-1], self.stopped, self.failed)


class OneStateRescue:
    """The rescue search's contact phases (``ActionFilter.landing`` on ``ActionFilter.rescue_grid``) for one state:
    ``landings(c1, theta1, dtheta1, r1, t)``, the same arithmetic as ``landing``'s on the candidates that can be safe
    (numpy's sin and cos are the C library's, as Python's math). Each rod speed's free phase is one trajectory in
    Python floats read at the grid's deltas; the stopper geometry runs in numpy on the (rdot, delta) rows that go on
    with the COM above ground and in the table, and on their reachable columns only."""

    def __init__(self, f, succ: list[list[int]]):
        """``f``: the ``action_filter.ActionFilter``; ``succ``: each part's successor experts, ascending."""
        self.f, self.succ = f, succ
        _, self.n_r, _, self.n_t = f.occupancy.shape
        self.r_cell = [(lo, hi - lo) for lo, hi in zip(f.table_lo[:2], f.table_hi[:2])]
        """(lo, hi - lo) of the table's r1 and r2 axes in the table's dtype, as ``ActionFilter._in_table``."""
        self._grids: dict[int, _RescueGrid] = {}

    def grid(self, c1: int) -> _RescueGrid:
        """Part c1's rescue grid and its state-free terms (built once)."""
        g = self._grids.get(c1)
        if g is None:
            g = self._grids[c1] = _RescueGrid(self.f, c1, self.succ[c1], self.n_t)
        return g

    def _free_phases(self, theta: float, dtheta: float, r: float, rdot: float, g: _RescueGrid, moves: list) -> list:
        """The free phase (``ActionFilter.free_phase``) of each delta that moves, from one trajectory in Python floats
        (``ActionFilter._scalar_trajectory``): [theta, dtheta, r, stopped, failed] (5 lists of D) at the deltas' ends."""
        f = self.f
        dt, euler, sin, grav = f.dt, f.integrator == "euler", math.sin, f.gravity
        two_rdot, step_r = 2.0 * rdot, dt * rdot  # the step's own first products
        ths, ws, rs, stops, fails = out = [[], [], [], [], []]
        k, stopped, failed = 0, False, False
        for n, h, mv in zip(g.n_whole, g.rest, moves):
            if mv and not (stopped or failed):
                if euler:  # inline: ActionFilter._scalar_trajectory's step
                    for _ in range(n - k):  # the whole steps from the last delta's to this one's
                        theta, dtheta, r = (theta + dt * dtheta, dtheta + dt * ((grav * sin(theta) - two_rdot * dtheta) / r),
                                            r + step_r)
                        if theta > HALF_PI or theta < -HALF_PI or dtheta <= 0:
                            break
                else:
                    for _ in range(n - k):
                        theta, dtheta, r = (float(v) for v in f._integrate((theta, dtheta, r), rdot, dt))
                        if theta > HALF_PI or theta < -HALF_PI or dtheta <= 0:
                            break
                if n > k:  # the flags where the trajectory stands (frozen from a stop or a failure on)
                    failed = abs(theta) > HALF_PI
                    stopped = not failed and dtheta <= 0
                    k = n
                if h > 0 and not (stopped or failed):  # the remainder step: this delta's end, not the trajectory's
                    if euler:
                        nt, nd, nr = theta + h * dtheta, dtheta + h * ((grav * sin(theta) - two_rdot * dtheta) / r), r + h * rdot
                    else:
                        nt, nd, nr = (float(v) for v in f._integrate((theta, dtheta, r), rdot, h))
                    now_failed = abs(nt) > HALF_PI
                    for seq, v in zip(out, (nt, nd, nr, not now_failed and nd <= 0, now_failed)):
                        seq.append(v)
                    continue
            ths.append(theta)
            ws.append(dtheta)
            rs.append(r)
            stops.append(stopped)
            fails.append(failed)
        return out

    def landings(self, c1: int, theta1: float, dtheta1: float, r1: float, t: float):
        """The safe candidates of state (c1, theta1, dtheta1 > 0, r1, t) on part c1's grid, by flat index into
        (S successors, R rdot, D delta, T theta2): (``stop``: the first candidate whose free phase stops (safe, done,
        no impulse), -1 if none; ``land``: the flat indices (L,) ascending of the candidates whose stopper lands,
        their impulse (N s), whether the fall ends there, and the state after the impact (theta1, dtheta1, r1, dr1))."""
        f, g = self.f, self.grid(c1)
        R, D, T = g.shape[1:]
        moves = g.moves & (r1 + g.shrink >= f.min_rod_length)  # (R, D)
        phases = np.array([self._free_phases(theta1, dtheta1, r1, rd, g, mv) for rd, mv in zip(g.rdot_list, moves.tolist())])
        th, w, r = phases[:, 0], phases[:, 1], phases[:, 2]  # (R, D) each
        live = moves & (phases[:, 4] == 0)  # moves and does not fail
        stops = np.flatnonzero(live & (phases[:, 3] != 0))
        stop = (g.first_s * R * D + int(stops[0])) * T + g.first_t if len(stops) and g.first_s >= 0 else -1
        cos_t = np.cos(th)
        y1 = r * cos_t
        lo, span = self.r_cell[0]
        cell_r1 = np.floor((r - lo) / span * self.n_r)
        rows = np.flatnonzero(live & (phases[:, 3] == 0) & (y1 > 0) & (cell_r1 >= 0) & (cell_r1 < self.n_r))  # (L,)
        empty = np.zeros(0)
        land = (np.zeros(0, np.int64), empty, np.zeros(0, bool), (empty, empty, empty, empty))
        if not len(rows):
            return stop, land
        # the rows' terms (L,), then the pairs (S, L, T) whose stopper can land in reach; integer gathers throughout
        sin_t, cos_t, y1, r, w, th, rdot, cell_r1, delta = (
            z.reshape(-1)[rows] for z in (np.sin(th), cos_t, y1, r, w, th, g.rdot_rd, cell_r1, g.delta_rd))
        xdot1, ydot1 = rdot * sin_t + r * cos_t * w, rdot * cos_t - r * sin_t * w  # the COM's velocity
        phi_c = cos_t[None, :, None] * g.cos_2[:, None, :] - sin_t[None, :, None] * g.sin_2[:, None, :]
        reach = (t + delta) * f.reach_rate
        s, a, j = np.nonzero((phi_c < -1e-6) & (g.wrapped[:, None, :] < reach[None, :, None]) & g.lands[:, None, :])
        if not len(s):
            return stop, land
        phi_c = phi_c[s, a, j]
        col = s * T + j
        sin_2, cos_2 = g.sin_2.reshape(-1)[col], g.cos_2.reshape(-1)[col]
        r2 = y1[a] / -phi_c
        phi_s = sin_t[a] * cos_2 + cos_t[a] * sin_2
        lo, span = self.r_cell[1]
        cell_r2 = np.floor((r2 - lo) / span * self.n_r)
        k = np.flatnonzero((r2 > 0) & (ydot1[a] - r2 * phi_s * w[a] < 0) & (cell_r2 >= 0) & (cell_r2 < self.n_r))
        k = k[f.occupancy[g.edge[s[k]], cell_r1[a[k]].astype(np.int64), cell_r2[k].astype(np.int64), g.cell.reshape(-1)[col[k]]]]
        if not len(k):
            return stop, land
        r2, phi_s, phi_c, col, ak = r2[k], phi_s[k], phi_c[k], col[k], a[k]
        xdot1, ydot1, w = xdot1[ak], ydot1[ak], w[ak]
        dx = r2 * phi_s
        impulse = -(ydot1 - dx * w) / (1.0 / f.mass + dx**2 / f.inertia)
        new_dtheta = w - dx * impulse / f.inertia
        new_theta = np.pi - np.mod(np.pi - (th[ak] + g.theta2.reshape(-1)[col] - np.pi), 2 * np.pi)  # to (-pi, pi]
        new_dr = -(xdot1 * phi_s + (ydot1 + impulse / f.mass) * phi_c)
        flat = (s[k] * (R * D) + rows[ak]) * T + j[k]
        return stop, (flat, impulse, new_dtheta <= 0, (new_theta, new_dtheta, r2, new_dr))

    def action(self, c1: int, flat: int) -> tuple[int, np.ndarray]:
        """(part, action (theta2 rad, delta s, rdot m/s)) of candidate ``flat`` of part c1's grid."""
        g = self.grid(c1)
        s, i, d, j = np.unravel_index(flat, g.shape)
        return int(g.succ[s]), np.array([float(g.theta2[s, j]), float(g.delta[d]), float(g.rdot[i])])


class _RescueGrid:
    """Part c1's rescue grid (``ActionFilter.rescue_grid``: S successors x R rdot x D delta x T theta2) and the terms
    of ``ActionFilter._phase`` that depend on no state, in its arithmetic."""

    def __init__(self, f, c1: int, succ: list[int], n_t: int):
        self.succ = np.asarray(succ, np.int64)
        theta2, delta, rdot = f.rescue_grid(c1, self.succ)
        self.theta2, self.delta, self.rdot = theta2[:, 0, 0], delta[0, :, 0], rdot[:, 0, 0]  # (S, T), (D,), (R,)
        theta2, delta, rdot = self.theta2, self.delta, self.rdot
        self.shape = (len(succ), len(rdot), len(delta), theta2.shape[1])
        self.per_part = len(rdot) * len(delta) * theta2.shape[1]
        """Candidates per successor: a flat index over ``shape`` divided by it is the successor's place in ``succ``."""
        in_box = (theta2 >= f.theta2_lo[c1, self.succ][:, None]) & (theta2 <= f.theta2_hi[c1, self.succ][:, None])
        in_box &= f.successors[c1, self.succ][:, None]
        cell = np.floor((theta2 - f.table_lo[2]) / (f.table_hi[2] - f.table_lo[2]) * n_t)
        in_table = (cell >= 0) & (cell < n_t)
        edge = f.edge_index[c1, self.succ]
        self.lands = in_box & in_table & (edge >= 0)[:, None]
        """(S, T) the columns whose stopper can land: in the box, in the table, on an edge."""
        self.sin_2, self.cos_2 = np.sin(theta2), np.cos(theta2)
        self.wrapped = np.abs(np.pi - np.mod(np.pi - (theta2 - f.theta2_hat[c1, self.succ][:, None]), 2 * np.pi))
        self.cell, self.edge = np.where(in_table, cell, 0).astype(np.int64), np.maximum(edge, 0)
        """(S, T) each column's theta2 cell in the table; (S,) each successor's edge (0 for none)."""
        has = np.flatnonzero(in_box.any(-1))
        self.first_s = int(has[0]) if len(has) else -1
        self.first_t = int(np.argmax(in_box[has[0]])) if len(has) else -1
        """The first successor with a column in its box, and that column: the first candidate of a row that stops."""
        n_whole = np.minimum(np.floor(delta / f.dt + 1e-4), f.n_substeps).astype(np.int64)
        rest = np.maximum(delta - n_whole * f.dt, 0.0)
        self.n_whole, self.rest = n_whole.tolist(), np.where(rest > 1e-4 * f.dt, rest, 0.0).tolist()
        self.rdot_list = rdot.tolist()
        self.moves = ((delta >= f.delta_min) & (delta <= f.delta_max))[None, :] & (np.abs(rdot) <= f.rdot_max)[:, None]
        self.shrink = np.minimum(rdot, 0.0)[:, None] * delta[None, :]
        """(R, D) the rod's change over the phase where it shortens (m): a row moves where r1 + shrink >= min length."""
        self.rdot_rd = np.broadcast_to(rdot[:, None], self.shrink.shape)
        self.delta_rd = np.broadcast_to(delta, self.shrink.shape)
