"""The action filter of one state in Python floats: a robot's query without numpy's per-call cost.

``ActionFilter.filter`` evaluates the whole candidate grid (``n_delta x n_theta2``
actions around the network's) with numpy; for one state each numpy call costs a
few microseconds whatever its size, and the grid takes some sixty of them. This
search gives the same answer from the other end: it visits the candidates in
the order of their distance to the action (ties by grid index, as ``argmin``
breaks them) and stops at the first feasible one, computing each delta row's
free phase and each theta2 column's terms only when a candidate first needs
them. The arithmetic is ``ActionFilter.outcome``'s, operation for operation, in
Python floats (IEEE float64 as numpy's), so the two agree but for the rare
candidate within rounding of a table cell's edge (``tests/test_query.py``).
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
        self.occupancy = f.occupancy
        self.delta_min, self.delta_max = float(f.delta_min), float(f.delta_max)
        self.rdot_max, self.min_rod, self.reach_rate = float(f.rdot_max), float(f.min_rod_length), float(f.reach_rate)
        self.gravity, self.dt, self.n_substeps = float(f.gravity), float(f.dt), int(f.n_substeps)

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
        u = np.asarray([((x - a_t) / span_t) ** 2 for x in theta2])
        w = np.asarray([((x - a_d) / span_d) ** 2 for x in delta])
        order = np.argsort(np.add.outer(w, u).ravel(), kind="stable").tolist()  # nearest first, ties by grid index
        if dtheta1 <= 0:  # the fall is already over: every candidate is feasible and safe
            k = order[0]
            return theta2[k % len(theta2)], delta[k // len(theta2)], True
        rows: dict[int, tuple | None] = {}
        cols: dict[int, tuple | None] = {}
        traj = _Trajectory(self, theta1, dtheta1, r1, a_r if abs(a_r) <= self.rdot_max else 0.0)
        moving = self.successors[c1][c2] and abs(a_r) <= self.rdot_max
        e, hat = self.edge_index[c1][c2], self.theta2_hat[c1][c2]
        n_t = len(theta2)
        for k in order:
            d, j = divmod(k, n_t)
            if d not in rows:
                dd = delta[d]
                moves = (moving and self.delta_min <= dd <= self.delta_max and r1 + min(a_r, 0.0) * dd >= self.min_rod)
                row = self._row(traj, dd, a_r, t) if moves else None
                # a row that neither stops nor fails lands nowhere without an edge, a COM above ground, a table cell
                rows[d] = row if row is not None and (row[0] or (e >= 0 and row[4] > 0 and row[9] >= 0)) else None
            row = rows[d]
            if row is None:
                continue
            if j not in cols:
                x = theta2[j]
                wrapped = math.pi - (math.pi - (x - hat)) % TWO_PI
                cols[j] = ((math.sin(x), math.cos(x), abs(wrapped), self._index(x, 2, self.n_t))
                           if lo_t <= x <= hi_t else None)
            col = cols[j]
            if col is None:
                continue
            if row[0] or (col[2] < row[8] and self._lands(row, col, e)):
                return theta2[j], delta[d], not row[1]
        return a_t, a_d, False

    def _row(self, traj, delta: float, rdot: float, t: float):
        """A delta candidate's free phase: (stopped or failed, failed, theta, dtheta, r, reach bound, r1 index) ."""
        n_whole = min(math.floor(delta / self.dt + 1e-4), self.n_substeps)
        rest = max(delta - n_whole * self.dt, 0.0)
        rest = rest if rest > 1e-4 * self.dt else 0.0
        theta, dtheta, r, stopped, failed = traj.at(n_whole)
        if not (stopped or failed) and rest > 0:
            nt, nd, nr = self._step(theta, dtheta, r, traj.rdot, rest)
            failed = abs(nt) > HALF_PI
            stopped = not failed and nd <= 0
            theta, dtheta, r = nt, nd, nr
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

    def _lands(self, row, col, e: int) -> bool:
        """The stopper of a candidate lands in reach, in the table, moving down (``ActionFilter.outcome``'s
        ``at_impact``)."""
        _, _, sin_t, cos_t, y1, ydot1, dtheta, r, reach, i_r1 = row
        sin_2, cos_2, wrapped, i_t = col
        phi_c = cos_t * cos_2 - sin_t * sin_2
        if not (phi_c < -1e-6 and y1 > 0 and wrapped < reach and e >= 0 and i_r1 >= 0 and i_t >= 0):
            return False
        r2 = y1 / -phi_c
        if not r2 > 0:
            return False
        phi_s = sin_t * cos_2 + cos_t * sin_2
        if not ydot1 - r2 * phi_s * dtheta < 0:
            return False
        i_r2 = self._index(r2, 1, self.n_r)
        return i_r2 >= 0 and bool(self.occupancy[e, i_r1, i_r2, i_t])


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
            g, dt, euler = search.gravity, search.dt, search.f.integrator == "euler"
            theta, dtheta, r = s[-1]
            while len(s) <= n:
                if euler:  # inline: the step's arithmetic of OneStateFilter._step
                    theta, dtheta, r = (theta + dt * dtheta, dtheta + dt * ((g * math.sin(theta) - 2.0 * rdot * dtheta) / r),
                                        r + dt * rdot)
                else:
                    theta, dtheta, r = search._step(theta, dtheta, r, rdot, dt)
                s.append((theta, dtheta, r))
                if abs(theta) > HALF_PI:
                    self.failed = True
                    break
                if dtheta <= 0:
                    self.stopped = True
                    break
        if n < len(s) - 1:  # before the last integrated step: still falling
            return (*s[n], False, False)
        return (*s[-1], self.stopped, self.failed)
