"""The query's local refinement with numpy alone: the deployment twin of ``fallmace.learning.mace.refine``.

At a greedy query the final action (after the filter and the fallback) gives way to the best of a small grid of
(theta2, delta) around it, rdot kept (``ActionFilterConfig.refine_window``, ``refine_n``): each candidate's one
contact phase in the abstract model (``ActionFilter.landing``) and, where the fall goes on, the critics of the state
it leaves. Score: the contact's reward 1 / (1 + j) where the fall ends there, else min(reward, max_j V_j(s')) over the
next contact's successors (-inf where it has none); unsafe candidates score -inf. The action itself is the grid's
middle candidate and stands unless another scores higher; ties go to the first in (delta, theta2) order, as
``argmax``. The arithmetic is float64 against JAX's float32, so the two agree but for candidates whose scores lie
within rounding of each other (``tests/test_refine.py``).
"""

from __future__ import annotations

import math

import numpy as np

from fallmace.deploy.one_state import TWO_PI, OneStateFilter
from fallmace.infra.export_format import offsets


class Refinement:
    """``refine(c1, theta1, dtheta1, r1, t, part, action)`` for a flat batch of states, from a ``Policy``'s filter,
    critics and successor table."""

    def __init__(self, policy, window: float, n: int):
        """``policy``: the ``policy.Policy`` whose filter (``ActionFilter``), ``features``, ``values`` and successors
        this search uses; ``window`` and ``n``: the export's ``refine_window`` and ``refine_n``."""
        self.policy, self.f = policy, policy.filter
        self.n = int(n)
        self.off = offsets(self.n, float(window))
        self.middle = (self.n // 2) * self.n + self.n // 2

    def __call__(self, c1, theta1, dtheta1, r1, t, part, action: np.ndarray) -> np.ndarray:
        """(B, 3) the refined actions of states (B,) for contacts ``part`` (B,) (-1: none, the action kept)."""
        p, f = self.policy, self.f
        c1, part = np.asarray(c1, np.int64), np.asarray(part, np.int64)
        c2 = np.maximum(part, 0)
        lo_t, hi_t = f.theta2_lo[c1, c2], f.theta2_hi[c1, c2]
        span_t = np.maximum(hi_t - lo_t, 1e-12)
        span_d = max(f.delta_max - f.delta_min, 1e-12)
        a_t, a_d, a_r = action[:, 0], action[:, 1], action[:, 2]
        g = lambda x: np.asarray(x)[:, None, None]  # noqa: E731
        theta2 = np.clip(g(a_t) + self.off * g(span_t), g(lo_t), g(hi_t))  # (B, 1, n)
        delta = np.clip(a_d[:, None, None] + self.off[:, None] * span_d, f.delta_min, f.delta_max)  # (B, n, 1)
        safe, done, impulse, (th, dth, r, dr) = f.landing(g(c1), g(theta1), g(dtheta1), g(r1), g(t), g(c2), theta2,
                                                          delta, g(a_r))
        shape = safe.shape
        rew = 1.0 / (1.0 + np.broadcast_to(impulse, shape))
        score = np.where(safe & done, rew, -np.inf).reshape(len(c1), -1)
        go_on = (safe & ~done).reshape(len(c1), -1)
        if go_on.any():
            rows, cols = np.nonzero(go_on)
            flat = lambda z: np.broadcast_to(z, shape).reshape(len(c1), -1)[rows, cols]  # noqa: E731
            x = p.features(c2[rows], flat(th), flat(dth), flat(r), flat(dr))
            v = np.where(p.successors[c2[rows]][:, : p.n_experts], p.values(x), -np.inf).max(-1)
            score[rows, cols] = np.minimum(flat(rew), v)
        best = np.argmax(score, -1)
        better = (part >= 0) & (score[np.arange(len(c1)), best] > score[:, self.middle])
        pick = lambda z: np.broadcast_to(z, shape).reshape(len(c1), -1)[np.arange(len(c1)), best]  # noqa: E731
        return np.stack([np.where(better, pick(theta2), a_t), np.where(better, pick(delta), a_d), a_r], -1)


class OneStateRefinement:
    """``Refinement`` of one state in Python floats (a robot's query): the candidates' landings term by term as
    ``ActionFilter.landing`` computes them, the free phase read off one trajectory (``one_state._Trajectory``), and
    one critic pass on the candidates that go on and could still win (a score is at most its reward)."""

    def __init__(self, policy, window: float, n: int, search: OneStateFilter):
        """``search``: the ``one_state.OneStateFilter`` whose tables and trajectory steps this search shares."""
        self.policy, self.s = policy, search
        self.off = [float(o) for o in offsets(int(n), float(window))]
        self.middle = (len(self.off) // 2) * len(self.off) + len(self.off) // 2
        f = policy.filter
        self.mass, self.inertia = float(f.mass), float(f.inertia)
        self.succ = [[e for e in range(policy.n_experts) if row[e]] for row in policy.successors.tolist()]
        """Each part's successor experts: the next state's critics that count."""
        k_s, b_s, k_h, b_h, _, b_o = policy._critic
        h = k_h.shape[1] // policy.n_experts
        k_o = [policy.critic["out"][0][e, :, 0] for e in range(policy.n_experts)]
        self.critics = []
        """Per part: the fused critics of its successors only, (k_s, b_s, k_h, b_h, k_out, b_out) as
        ``Policy.values`` multiplies them, or None where it has none."""
        for succ in self.succ:
            if not succ:
                self.critics.append(None)
                continue
            cols = np.concatenate([np.arange(e * h, (e + 1) * h) for e in succ])
            out = np.zeros((len(succ) * h, len(succ)))
            for i, e in enumerate(succ):
                out[i * h:(i + 1) * h, i] = k_o[e]
            self.critics.append((k_s, b_s, np.ascontiguousarray(k_h[:, cols]), b_h[cols], out, b_o[succ]))

    def __call__(self, c1: int, theta1: float, dtheta1: float, r1: float, t: float, part: int, a_t: float, a_d: float,
                 a_r: float) -> tuple[float, float]:
        """The refined (theta2, delta) of the action (a_t, a_d, a_r) for contact ``part`` (rdot stays a_r)."""
        s = self.s
        if dtheta1 <= 0:  # the fall is over: every candidate scores 1, the action stands
            return a_t, a_d
        lo_t, hi_t = s.theta2_lo[c1][part], s.theta2_hi[c1][part]
        span_t, span_d = s.theta2_span[c1][part], max(s.delta_max - s.delta_min, 1e-12)
        theta2 = [min(max(a_t + o * span_t, lo_t), hi_t) for o in self.off]
        delta = [min(max(a_d + o * span_d, s.delta_min), s.delta_max) for o in self.off]
        e, hat = s.edge_index[c1][part], s.theta2_hat[c1][part]
        moving = s.successors[c1][part] and abs(a_r) <= s.rdot_max
        traj = s.trajectory(theta1, dtheta1, r1, a_r if abs(a_r) <= s.rdot_max else 0.0)
        cols = []
        for x in theta2:
            wrapped = math.pi - (math.pi - (x - hat)) % TWO_PI
            cols.append((math.sin(x), math.cos(x), abs(wrapped), s._index(x, 2, s.n_t), lo_t <= x <= hi_t, x))
        n_r, n_t, m, inertia = s.n_r, s.n_t, self.mass, self.inertia
        lo_r2, span_r2 = s.table[1]
        rows = []  # (flat index, reward, done, next state) of the safe candidates
        for d, dd in enumerate(delta):
            if not (moving and s.delta_min <= dd <= s.delta_max and r1 + min(a_r, 0.0) * dd >= s.min_rod):
                continue  # the candidate does not move: infeasible
            theta, dth, r, stopped, failed = s.free_end(traj, dd)
            if failed:
                continue
            if stopped:  # the fall ends in the free phase: every candidate in the box is safe, no impulse, reward 1
                rows.extend((d * len(cols) + j, 1.0, True, None) for j, c in enumerate(cols) if c[4])
                continue
            sin_t, cos_t = math.sin(theta), math.cos(theta)
            y1, reach, i_r1 = r * cos_t, (t + dd) * s.reach_rate, s._index(r, 0, n_r)
            xdot1, ydot1 = a_r * sin_t + r * cos_t * dth, a_r * cos_t - r * sin_t * dth
            if not (y1 > 0 and e >= 0 and i_r1 >= 0):
                continue
            for j, (sin_2, cos_2, wrapped, i_t, in_box, x) in enumerate(cols):
                phi_c = cos_t * cos_2 - sin_t * sin_2
                if not (in_box and phi_c < -1e-6 and wrapped < reach and i_t >= 0):
                    continue
                r2 = y1 / -phi_c
                phi_s = sin_t * cos_2 + cos_t * sin_2
                if not (r2 > 0 and ydot1 - r2 * phi_s * dth < 0):
                    continue
                i_r2 = math.floor((r2 - lo_r2) / span_r2 * n_r)  # s._index(r2, 1, n_r), inline (r2 > 0: finite)
                if not 0 <= i_r2 < n_r or not s.cells[((e * n_r + i_r1) * n_r + i_r2) * n_t + i_t]:
                    continue
                dx = r2 * phi_s
                jmp = -(ydot1 - dx * dth) / (1.0 / m + dx**2 / inertia)
                new_dtheta = dth - dx * jmp / inertia
                nxt = (math.pi - (math.pi - (theta + x - math.pi)) % TWO_PI, new_dtheta, r2,
                       -(xdot1 * phi_s + (ydot1 + jmp / m) * phi_c))
                rows.append((d * len(cols) + j, 1.0 / (1.0 + jmp), new_dtheta <= 0, nxt))
        return self._best(rows, part, theta2, delta, a_t, a_d)

    def _best(self, rows, part, theta2, delta, a_t, a_d):
        """The grid's best by score, the action itself where nothing scores higher than it."""
        score = {k: rew for k, rew, done, _ in rows if done}
        best_done = max(score.values(), default=-math.inf)
        # A score is at most its reward: only the candidates that go on and could reach the best need the critics
        # (the middle one always, whose score the choice is against; equal rewards too, for argmax's order).
        go_on = [(k, rew, nxt) for k, rew, done, nxt in rows if not done and (rew >= best_done or k == self.middle)]
        critics = self.critics[part]
        if go_on and critics is not None:
            p = self.policy
            # The features of the next states as Policy.features builds them (the one-hot of the new contact, then
            # theta1, r1, dr1, dtheta1 normalised), without its broadcasting; the successors' critics alone.
            x = np.zeros((len(go_on), p.n_parts + 4))
            x[:, part] = 1.0
            x[:, p.n_parts:] = (np.array([(g[2][0], g[2][2], g[2][3], g[2][1]) for g in go_on]) - p._mid) / p._half
            k_s, b_s, k_h, b_h, k_out, b_out = critics
            v = np.tanh(np.tanh(x @ k_s + b_s) @ k_h + b_h) @ k_out + b_out
            for (k, rew, _), best_v in zip(go_on, v.max(-1).tolist()):
                score[k] = min(rew, best_v)
        if not score:
            return a_t, a_d
        best_k, best = None, -math.inf
        for k in sorted(score):  # the first of equal maxima in (delta, theta2) order, as argmax
            if score[k] > best:
                best_k, best = k, score[k]
        if best > score.get(self.middle, -math.inf):
            d, j = divmod(best_k, len(theta2))
            return theta2[j], delta[d]
        return a_t, a_d
