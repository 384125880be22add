"""The policy's action filter with numpy alone: the deployment twin of ``fallmace.learning.action_filter``.

It re-states, in numpy and float64, the parts of the abstract model
(``fallmace.model.abstract``) that decide whether an action is feasible: the free
phase (Euler or RK4 steps of ``dt``), the stopper geometry, the kinematic
table, the reachability window and the impact's sign. ``tests/test_train.py``
checks it against the JAX model.
"""

from __future__ import annotations

import math

import numpy as np

from fallmace.infra.export_format import RESCUE_N_DELTA, RESCUE_N_RDOT, RESCUE_N_THETA2, offsets, rescue_axis

HALF_PI = np.pi / 2


class ActionFilter:
    """Feasibility of abstract actions and the nearest feasible action, from a policy export's arrays and meta."""

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict):
        m = meta["model"]
        self.mass, self.inertia, self.gravity = m["mass"], m["inertia"], m["gravity"]
        self.dt, self.integrator, self.n_substeps = m["dt"], m["integrator"], m["n_substeps"]
        self.reach_rate, self.min_rod_length = m["reach_rate"], m["min_rod_length"]
        self.delta_min, self.delta_max = meta["delta_range"]
        self.rdot_max = meta["rdot_max"]
        self.window, self.n_theta2, self.n_delta = (meta["action_filter"][k] for k in ("window", "n_theta2", "n_delta"))
        self.successors = arrays["successors"].astype(bool)
        self.theta2_lo, self.theta2_hi = arrays["theta2_lo"], arrays["theta2_hi"]
        self.theta2_hat, self.edge_index = arrays["theta2_hat"], arrays["edge_index"]
        self.occupancy = arrays["occupancy"].astype(bool)
        self.table_lo, self.table_hi = arrays["table_lo"], arrays["table_hi"]

    # ------------------------------------------------------------------ the model (abstract.py)

    def _derivative(self, theta, dtheta, r, rdot):
        return dtheta, (self.gravity * np.sin(theta) - 2.0 * rdot * dtheta) / r, rdot

    def _integrate(self, y, rdot, h):
        k1 = self._derivative(*y, rdot)
        if self.integrator == "euler":
            return tuple(a + h * b for a, b in zip(y, k1))
        k2 = self._derivative(*(a + h / 2 * b for a, b in zip(y, k1)), rdot)
        k3 = self._derivative(*(a + h / 2 * b for a, b in zip(y, k2)), rdot)
        k4 = self._derivative(*(a + h * b for a, b in zip(y, k3)), rdot)
        return tuple(a + h / 6 * (p + 2 * q + 2 * s + u) for a, p, q, s, u in zip(y, k1, k2, k3, k4))

    def free_phase(self, theta, dtheta, r, delta, rdot):
        """(theta1, dtheta1, r1) after ``delta`` s, and whether the fall stopped or failed on the way.

        Whole steps of dt, then the remainder, freezing at the first stop or
        failure (as ``abstract.free_phase``). The trajectory depends on the state
        and rdot only, so it is integrated once, as far as the longest delta
        (or until every state has stopped or failed), and each delta reads its
        whole-step state from it.
        """
        shape = np.broadcast_shapes(np.shape(theta), np.shape(dtheta), np.shape(r), np.shape(rdot))
        delta = np.asarray(delta, np.float64)
        n_whole = np.minimum(np.floor(delta / self.dt + 1e-4), self.n_substeps).astype(np.int64)
        rest = np.maximum(delta - n_whole * self.dt, 0.0)
        rest = np.where(rest > 1e-4 * self.dt, rest, 0.0)
        n_max = int(n_whole.max(initial=0))
        out_shape = np.broadcast_shapes(shape, delta.shape)
        idx = np.broadcast_to(n_whole, out_shape)
        if math.prod(shape) == 1:  # one state (a robot's query): the trajectory in Python floats, far cheaper per step
            one = lambda x: float(np.reshape(x, -1)[0])  # noqa: E731
            traj = self._scalar_trajectory(one(theta), one(dtheta), one(r), one(rdot), n_max)
            y = tuple(traj[i][idx] for i in range(3))
            stopped, failed = traj[3][idx], traj[4][idx]
        else:
            y = tuple(np.broadcast_to(np.asarray(x, np.float64), shape).copy() for x in (theta, dtheta, r))
            stopped, failed = y[1] <= 0, np.zeros(shape, bool)
            traj, flags = [y], [(stopped, failed)]
            for _ in range(n_max):
                active = ~stopped & ~failed
                if not active.any():  # every state is frozen: the rest of the trajectory repeats the last entry
                    break
                new = self._integrate(y, rdot, self.dt)
                now_failed = active & (np.abs(new[0]) > HALF_PI)
                now_stopped = active & ~now_failed & (new[1] <= 0)
                y = tuple(np.where(active, n, o) for n, o in zip(new, y))
                stopped, failed = stopped | now_stopped, failed | now_failed
                traj.append(y)
                flags.append((stopped, failed))
            at = np.minimum(idx, len(traj) - 1)[None]
            pick = lambda seq: np.take_along_axis(np.stack([np.broadcast_to(x, out_shape) for x in seq]), at, 0)[0]  # noqa: E731
            y = tuple(pick([t[i] for t in traj]) for i in range(3))
            stopped, failed = pick([f[0] for f in flags]), pick([f[1] for f in flags])
        active = ~stopped & ~failed & (rest > 0)
        new = self._integrate(y, np.broadcast_to(rdot, out_shape), rest)
        now_failed = active & (np.abs(new[0]) > HALF_PI)
        now_stopped = active & ~now_failed & (new[1] <= 0)
        y = tuple(np.where(active, n, o) for n, o in zip(new, y))
        return y, stopped | now_stopped, failed | now_failed

    def _scalar_trajectory(self, theta, dtheta, r, rdot, n):
        """The free phase's whole-step states of one state, steps 0..n: arrays theta, dtheta, r, stopped, failed (n + 1,).

        The loop ends at the first stop or failure; the frozen state fills the rest."""
        g, dt = self.gravity, self.dt
        stopped, failed = dtheta <= 0, False
        ths, ws, rs = [theta], [dtheta], [r]
        k = 0
        while k < n and not (stopped or failed):
            if self.integrator == "euler":
                theta, dtheta, r = (theta + dt * dtheta, dtheta + dt * ((g * math.sin(theta) - 2.0 * rdot * dtheta) / r),
                                    r + dt * rdot)
            else:
                theta, dtheta, r = (float(v) for v in self._integrate((theta, dtheta, r), rdot, dt))
            failed = abs(theta) > HALF_PI
            stopped = not failed and dtheta <= 0
            ths.append(theta)
            ws.append(dtheta)
            rs.append(r)
            k += 1
        m = len(ths)
        pad = n + 1 - m
        out = [np.array(ths + [theta] * pad), np.array(ws + [dtheta] * pad), np.array(rs + [r] * pad)]
        flags = np.zeros(n + 1, bool)
        flags[m - 1:] = True  # the last integrated state on carries the final flag
        out.append(flags if stopped else np.zeros(n + 1, bool))
        out.append(flags if failed else np.zeros(n + 1, bool))
        return out

    def _in_table(self, c1, c2, r1, r2, theta2):
        _, n_r, _, n_t = self.occupancy.shape
        idx, inside = [], True
        for x, lo, hi, n in ((r1, self.table_lo[0], self.table_hi[0], n_r), (r2, self.table_lo[1], self.table_hi[1], n_r),
                             (theta2, self.table_lo[2], self.table_hi[2], n_t)):
            f = np.floor((x - lo) / (hi - lo) * n)
            ok = (f >= 0) & (f < n)  # False for a non-finite x
            inside = inside & ok
            idx.append(np.where(ok, f, 0).astype(np.int64))
        e = self.edge_index[c1, c2]
        return inside & (e >= 0) & self.occupancy[np.maximum(e, 0), idx[0], idx[1], idx[2]]

    def feasible(self, c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot):
        """Whether the action (theta2, delta, rdot) for contact c2 is feasible (broadcast shapes)."""
        return self.outcome(c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot)[0]

    def safe(self, c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot):
        """Whether the action is feasible and the body does not lie flat before its stopper lands (no torso impact)."""
        feasible, failed = self.outcome(c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot)
        return feasible & ~failed

    def _phase(self, c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot):
        """The terms of ``abstract.phase`` that ``outcome`` and ``landing`` share (broadcast shapes): (ok: the action
        moves and lies in its box, the free phase's end (theta, dtheta, r), stopped, failed, at_impact, already,
        (sin, cos) of theta1 + theta2 at the end, r2, and the COM velocity (xdot1, ydot1) there)."""
        c1, c2 = np.asarray(c1, np.int64), np.asarray(c2, np.int64)
        moves = (self.successors[c1, c2] & (delta >= self.delta_min) & (delta <= self.delta_max)
                 & (np.abs(rdot) <= self.rdot_max) & (r1 + np.minimum(rdot, 0.0) * delta >= self.min_rod_length))
        in_box = (theta2 >= self.theta2_lo[c1, c2]) & (theta2 <= self.theta2_hi[c1, c2])
        # Candidates that do not move are infeasible whatever the phase gives; rdot is masked on its own
        # shape so that one state's trajectory serves every delta.
        safe_rdot = np.where(np.abs(rdot) <= self.rdot_max, rdot, 0.0)
        (th, dth, r), stopped, failed = self.free_phase(theta1, dtheta1, r1, np.where(moves, delta, 0.0), safe_rdot)
        sin_t, cos_t, sin_2, cos_2 = np.sin(th), np.cos(th), np.sin(theta2), np.cos(theta2)
        phi_s = sin_t * cos_2 + cos_t * sin_2
        phi_c = cos_t * cos_2 - sin_t * sin_2
        y1 = r * cos_t
        hits = (phi_c < -1e-6) & (y1 > 0)
        r2 = np.where(hits, y1 / -np.where(hits, phi_c, -1.0), 0.0)
        hits = hits & (r2 > 0)
        xdot1, ydot1 = rdot * sin_t + r * cos_t * dth, rdot * cos_t - r * sin_t * dth
        ydot2 = ydot1 - r2 * phi_s * dth
        wrapped = np.pi - np.mod(np.pi - (theta2 - self.theta2_hat[c1, c2]), 2 * np.pi)
        reachable = np.abs(wrapped) < (t + delta) * self.reach_rate
        at_impact = hits & self._in_table(c1, c2, r, r2, theta2) & reachable & (ydot2 < 0)
        already = np.asarray(dtheta1) <= 0
        return moves & in_box, (th, dth, r), stopped, failed, at_impact, already, (phi_s, phi_c), r2, (xdot1, ydot1)

    def outcome(self, c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot):
        """(feasible, failed) of the action (theta2, delta, rdot) for contact c2 (broadcast shapes), as
        ``abstract.phase``'s ``feasible`` and ``failed``."""
        ok, _, stopped, failed, at_impact, already, *_ = self._phase(c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot)
        feasible = already | (ok & (stopped | failed | at_impact))
        return feasible, ~already & np.where(feasible, failed, ~self.rotates_back(theta1, dtheta1, r1))

    def landing(self, c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot):
        """``abstract.phase`` of the action for contact c2 (broadcast shapes), as far as the rescue search needs it:
        (safe, done, impulse (N s), the state after the impact (theta1, dtheta1, r1, dr1)) where safe is feasible and
        not lying flat before the stopper lands. The impulse and state are the phase's where safe, else unspecified."""
        ok, (th, dth, _), stopped, failed, at_impact, already, (phi_s, phi_c), r2, (xdot1, ydot1) = self._phase(
            c1, theta1, dtheta1, r1, t, c2, theta2, delta, rdot)
        safe = already | (ok & ~failed & (stopped | at_impact))
        landed = safe & ~already & ~stopped
        dx = r2 * phi_s
        j = -(ydot1 - dx * dth) / (1.0 / self.mass + dx**2 / self.inertia)
        new_dtheta = dth - dx * j / self.inertia
        impulse = np.where(landed, j, 0.0)
        done = ~landed | (new_dtheta <= 0)
        new_theta = np.pi - np.mod(np.pi - (th + theta2 - np.pi), 2 * np.pi)  # wrapped to (-pi, pi]
        new_dr = -(xdot1 * phi_s + (ydot1 + j / self.mass) * phi_c)
        return safe, done, impulse, (new_theta, new_dtheta, r2, new_dr)

    def rescue_grid(self, c1, c2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rescue search's candidates over the whole box of edge c1 -> c2 (``learning.action_filter.box_grid``):
        theta2 (..., 1, 1, T), delta (1, D, 1), rdot (R, 1, 1)."""
        theta2 = rescue_axis(self.theta2_lo[c1, c2], self.theta2_hi[c1, c2], RESCUE_N_THETA2)[..., None, None, :]
        delta = rescue_axis(self.delta_min, self.delta_max, RESCUE_N_DELTA)[None, :, None]
        rdot = rescue_axis(-self.rdot_max, self.rdot_max, RESCUE_N_RDOT)[:, None, None]
        return theta2, delta, rdot

    def rotates_back(self, theta1, dtheta1, r1):
        """With no stopper, the body rotates back instead of lying flat (``abstract.fall_without_stopper``)."""
        th, w, r = (np.asarray(x, np.float64) for x in (theta1, dtheta1, r1))
        passes = (th >= 0) | (w**2 > 2 * self.gravity * (1 - np.cos(th)) / np.maximum(r, 1e-6))
        return (w <= 0) | ~passes

    # ------------------------------------------------------------------ the filter (learning/action_filter.py)

    def nearest_feasible(self, c1, theta1, dtheta1, r1, t, c2, action: np.ndarray) -> np.ndarray:
        """(..., 3) actions -> the nearest feasible (theta2, delta) on the candidate grid; rdot kept."""
        return self.filter(c1, theta1, dtheta1, r1, t, c2, action)[0]

    def filter(self, c1, theta1, dtheta1, r1, t, c2, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``nearest_feasible`` and whether the returned action is ``safe``: (action (..., 3), safe (...,)).

        The grid's outcome gives both: the nearest feasible candidate is safe unless its free phase lays the body
        flat; where no candidate is feasible the action (itself a candidate) is returned, and it is not safe."""
        if self.window == 0:
            return action, self.safe(c1, theta1, dtheta1, r1, t, c2, action[..., 0], action[..., 1], action[..., 2])
        c1, c2 = np.asarray(c1, np.int64), np.asarray(c2, np.int64)
        lo_t, hi_t = self.theta2_lo[c1, c2], self.theta2_hi[c1, c2]
        span_t, span_d = np.maximum(hi_t - lo_t, 1e-12), self.delta_max - self.delta_min
        off_t, off_d = offsets(self.n_theta2, self.window), offsets(self.n_delta, self.window)
        a_t, a_d, a_r = action[..., 0], action[..., 1], action[..., 2]
        g = lambda x: np.asarray(x)[..., None, None]  # noqa: E731
        theta2 = np.clip(g(a_t) + off_t * g(span_t), g(lo_t), g(hi_t))  # (..., 1, n_theta2)
        delta = np.clip(a_d[..., None, None] + off_d[:, None] * span_d, self.delta_min, self.delta_max)  # (..., n_delta, 1)
        ok, failed = self.outcome(g(c1), g(theta1), g(dtheta1), g(r1), g(t), g(c2), theta2, delta, g(a_r))
        dist = ((theta2 - g(a_t)) / g(span_t)) ** 2 + ((delta - g(a_d)) / span_d) ** 2
        dist = np.where(ok, dist, np.inf).reshape(*ok.shape[:-2], -1)
        best = np.argmin(dist, -1)[..., None]
        found = np.isfinite(np.take_along_axis(dist, best, -1)[..., 0])
        pick = lambda x: np.take_along_axis(np.broadcast_to(x, ok.shape).reshape(dist.shape), best, -1)[..., 0]  # noqa: E731
        filtered = np.stack([np.where(found, pick(theta2), a_t), np.where(found, pick(delta), a_d), a_r], -1)
        return filtered, found & ~pick(failed)
