"""The exported MACE policy with numpy alone (no JAX): for deployment on a robot.

    policy = Policy.load("runs/<run>/policy.npz")
    part, action = policy(c1, theta1, dtheta1, r1, dr1, t)   # scalars or arrays of one broadcast shape

The inputs are the abstract model's state at the start of a contact phase (``docs/model.md``), in SI units:

    c1       int    the current contact, an index into ``policy.parts``, in [0, len(policy.parts))
    theta1   rad    rod angle from the vertical, forward positive, in [-pi/2, pi/2]
    dtheta1  rad/s  rod angular velocity, in (-1000, 1000); <= 0 means the fall is over (the body rotates back)
    r1       m      pivot-to-COM rod length, in (0, 10); the robot's own range is ``policy.r_range``
    dr1      m/s    radial COM velocity, in (-1000, 1000); default 0
    t        s      time since the fall began, in [0, inf); default 0, the strictest for the filter

Every value must be finite, c1 an integer (1.7, -1, a bool or a string are refused, never truncated or wrapped),
and the shapes must broadcast together. A bad input raises one ``InputError`` (a ``ValueError``;
``InputTypeError``, also a ``TypeError``, for a wrong type) naming the field, the allowed range and the first
bad value, and no action is returned: the caller must not act on that query (keep the last command or the robot's
own safe behaviour) and fix its state estimate. States with dtheta1 <= 0 (already over) or r1 outside
``policy.r_range`` (the rod lengths the robot's kinematic tables cover) are accepted, but the model has no fall to
plan there: the action means nothing.

``part`` is the next contact body part (index into ``policy.parts``, -1 if c1
has no successor) and ``action`` its (theta2 rad, delta s, rdot m/s), after the
action filter (``fallmace.deploy.action_filter``; ``apply_filter=False`` gives the network's
own action). ``t`` is used by the filter's reachability test.
"""

from __future__ import annotations

import pathlib

import numpy as np

from fallmace.deploy.action_filter import ActionFilter
from fallmace.deploy.one_state import OneStateFilter, OneStateRescue
from fallmace.deploy.refine import OneStateRefinement, Refinement
from fallmace.infra.export_format import EXPORT_FORMAT, read_export
from fallmace.infra.state_domain import InputError, InputTypeError, check_fields, check_scalars

__all__ = ["InputError", "InputTypeError", "Policy"]


RESCUE_CRITIC_CHUNK = 8
"""Candidates per critic pass of the rescue search (best reward first; it stops once none left can win): the first
pass settles nearly every state. Keep it under 32: from about 64 rows OpenBLAS splits the critic's products over
threads, which on a busy host costs milliseconds a product."""


class Policy:
    def __init__(self, arrays: dict[str, np.ndarray], meta: dict):
        if meta.get("format") != EXPORT_FORMAT:
            raise ValueError(f"not a fallmace policy export (format {meta.get('format')!r})")
        self.meta = meta
        self.parts: list[str] = meta["parts"]
        self.n_experts: int = meta["n_experts"]
        self.successors = arrays["successors"].astype(bool)
        self.theta2_lo, self.theta2_hi = arrays["theta2_lo"], arrays["theta2_hi"]
        self.delta_range = meta["delta_range"]
        self.rdot_max = meta["rdot_max"]
        f = meta["features"]
        self.n_parts = f["n_parts"]
        self.norm = np.asarray([[0.0, f["theta1_half"]], [f["r_mid"], f["r_half"]], [0.0, f["dr1_half"]],
                                [f["dtheta1_mid"], f["dtheta1_half"]]])
        """(4, 2) (mid, half) of theta1, r1, dr1, dtheta1: the network's input normalisation, from the export."""

        def layer(prefix, name):
            return (arrays[f"{prefix}['{name}']['kernel']"].astype(np.float64),
                    arrays[f"{prefix}['{name}']['bias']"].astype(np.float64))

        self.critic = {n: layer("critic", n) for n in meta["layers"]["critic"]}
        self.actor = {n: layer("actor", n) for n in meta["layers"]["actor"]}
        # The critics fused: their hidden layers side by side as one (h, n h) matrix, their outputs one block-diagonal
        # (n h, n) matrix.
        (k_s, b_s), (k_h, b_h), (k_o, b_o) = (self.critic[n] for n in ("shared", "hidden", "out"))
        n, h, o = k_h.shape
        k_out = np.zeros((n * o, n))  # block diagonal: critic e's output weights in column e
        for e in range(n):
            k_out[e * o:(e + 1) * o, e] = k_o[e, :, 0]
        self._critic = (k_s, b_s, np.ascontiguousarray(k_h.transpose(1, 0, 2).reshape(h, n * o)), b_h.reshape(n * o),
                        k_out, b_o[..., 0])
        self._actor = [tuple((k[e], b[e]) for k, b in (self.actor[name] for name in ("hidden0", "hidden1", "hidden2", "out")))
                       for e in range(self.n_experts)]
        """Each expert's actor layers [(kernel, bias), ...]: a query runs the chosen expert's only."""
        self._onehot = np.eye(self.n_parts)
        self._mid, self._half = self.norm[:, 0], self.norm[:, 1]
        self.filter = ActionFilter(arrays, meta)
        self._one_filter = OneStateFilter(self.filter) if self.filter.window > 0 else None
        n_e = self.n_experts
        self._box = np.stack([np.stack(np.broadcast_arrays(self.theta2_lo[:, :n_e], self.delta_range[0], -self.rdot_max), -1),
                              np.stack(np.broadcast_arrays(self.theta2_hi[:, :n_e], self.delta_range[1], self.rdot_max), -1)])
        """(2, n_parts, n_experts, 3) float64 lo and hi of each edge's action box (theta2, delta, rdot)."""
        self._succ = [[int(e) for e in np.nonzero(row[:n_e])[0]] for row in self.successors]
        """Each part's successor experts, ascending."""
        self._rescuer = OneStateRescue(self.filter, self._succ)
        self._fallback = bool(meta["action_filter"].get("fallback", False))
        refine_window = float(meta["action_filter"].get("refine_window", 0.0))  # exports before the field: none
        refine_n = meta["action_filter"].get("refine_n", 5)
        self._refine = Refinement(self, refine_window, refine_n) if refine_window > 0 else None
        """The query's local refinement of a batch (``refine.Refinement``), None where the export has none."""
        self._one_refine = (OneStateRefinement(self, refine_window, refine_n, self._one_filter or OneStateFilter(self.filter))
                            if refine_window > 0 else None)
        """The same for one state in Python floats (``refine.OneStateRefinement``)."""
        self.actor_gain = float(meta.get("actor_gain", 1.0))  # exports before the field: the plain tanh squash
        self.r_range: tuple[float, float] = (float(self.filter.table_lo[0]), float(self.filter.table_hi[0]))
        """(lo, hi) rod lengths (m) the robot's kinematic tables cover; from an r1 far outside, no stopper lands."""

    @classmethod
    def load(cls, path: str | pathlib.Path) -> Policy:
        arrays, meta = read_export(path)
        return cls(arrays, meta)

    def features(self, c1, theta1, dtheta1, r1, dr1) -> np.ndarray:
        """(..., n_parts + 4) network inputs: c1 one-hot, then theta1, r1, dr1, dtheta1 normalised."""
        cont = (np.stack(np.broadcast_arrays(theta1, r1, dr1, dtheta1), -1) - self._mid) / self._half
        onehot = self._onehot[np.asarray(c1, int)]
        shape = np.broadcast_shapes(onehot.shape[:-1], cont.shape[:-1])
        return np.concatenate([np.broadcast_to(onehot, (*shape, self.n_parts)), np.broadcast_to(cont, (*shape, 4))], -1)

    def values(self, x: np.ndarray) -> np.ndarray:
        """(..., n) critic values of features ``x`` (..., n_parts + 4)."""
        k_s, b_s, k_h, b_h, k_o, b_o = self._critic
        return np.tanh(np.tanh(x @ k_s + b_s) @ k_h + b_h) @ k_o + b_o

    def expert_actions(self, x: np.ndarray, experts: np.ndarray) -> np.ndarray:
        """(B, 3) unsquashed outputs of actor ``experts[i]`` (B,) on features ``x[i]`` (B, n_parts + 4): one pass per
        distinct expert over its rows."""
        out = np.empty((len(experts), 3))
        for e in np.unique(experts):
            rows = experts == e
            h = x[rows]
            *hidden, (k, b) = self._actor[e]
            for kh, bh in hidden:
                h = np.tanh(h @ kh + bh)
            out[rows] = h @ k + b
        return out

    def raw_actions(self, x: np.ndarray) -> np.ndarray:
        """(..., n, 3) unsquashed outputs of every actor."""
        flat = x.reshape(-1, x.shape[-1])
        each = [self.expert_actions(flat, np.full(len(flat), e)) for e in range(self.n_experts)]
        return np.stack(each, -2).reshape(*x.shape[:-1], self.n_experts, 3)

    def check_inputs(self, c1, theta1, dtheta1, r1, dr1=0.0, t=0.0) -> tuple[np.ndarray, ...]:
        """The inputs as numpy arrays (c1 int64, the others float64; shapes as given, which broadcast together); a
        state outside the contract of the module docstring raises ``InputError`` naming the field."""
        fields = check_fields(dict(c1=c1, theta1=theta1, dtheta1=dtheta1, r1=r1, dr1=dr1, t=t), self.n_parts,
                              "Policy: ", self.parts)
        return tuple(fields.values())

    def __call__(self, c1, theta1, dtheta1, r1, dr1=0.0, t=0.0, apply_filter: bool = True):
        """The next contact part (-1: no successor) and its action (..., 3) for states of any batch shape.

        The inputs are checked first (``check_inputs``): a bad one raises ``InputError`` and no action is returned.
        With the filter, and the export's ``action_filter.fallback``, a choice whose filtered action would end the
        fall on the torso in the abstract model gives way to the best-valued successor whose action does not (the
        JAX policy's ``mace._safe_choice``); with the export's ``action_filter.refine_window`` the final action then
        gives way to the best of its local grid (``refine.Refinement``, the JAX policy's ``mace.refine``). Only the
        chosen expert's actor runs, and only the states that need the fallback try the other experts, in the order of
        their values."""
        if self._one_filter is not None or not apply_filter:  # one state in Python numbers: a robot's query
            one = check_scalars(dict(c1=c1, theta1=theta1, dtheta1=dtheta1, r1=r1, dr1=dr1, t=t), self.n_parts)
            if one is not None:
                return self._one(*one.values(), apply_filter)
        c1, theta1, dtheta1, r1, dr1, t = self.check_inputs(c1, theta1, dtheta1, r1, dr1, t)
        shape = np.broadcast_shapes(*(np.shape(z) for z in (c1, theta1, dtheta1, r1, dr1, t)))
        if shape == () and (self._one_filter is not None or not apply_filter):  # one state given as arrays
            return self._one(int(c1), float(theta1), float(dtheta1), float(r1), float(dr1), float(t), apply_filter)
        if 0 in shape:  # an empty batch: nothing to act on
            return np.zeros(shape, np.int64), np.zeros((*shape, 3))
        c1, theta1, dtheta1, r1, dr1, t = (np.broadcast_to(z, shape).reshape(-1) for z in (c1, theta1, dtheta1, r1, dr1, t))
        x = self.features(c1, theta1, dtheta1, r1, dr1)  # (B, n_parts + 4): the batch is flat from here
        mask = self.successors[c1][:, : self.n_experts]
        v = np.where(mask, self.values(x), -np.inf)
        part = np.argmax(v, -1)
        state = (c1, theta1, dtheta1, r1, t)
        action, safe = self._action(state, part, self.expert_actions(x, part), apply_filter)
        has = mask.any(-1)
        if apply_filter and self.meta["action_filter"].get("fallback", False):
            bad = np.nonzero(has & ~safe)[0]
            if len(bad):
                order = np.argsort(-v[bad], -1, kind="stable")  # experts by value, best first
                found = np.zeros(len(bad), bool)
                for k in range(order.shape[-1]):
                    cand = order[:, k]
                    # the chosen expert itself (its action is not safe) and the masked ones are skipped
                    ok = np.isfinite(v[bad, cand]) & ~found & (cand != part[bad])
                    if not ok.any():
                        continue
                    rows, cand = bad[ok], cand[ok]
                    a, ok_safe = self._action(tuple(z[rows] for z in state), cand, self.expert_actions(x[rows], cand), True)
                    part[rows[ok_safe]], action[rows[ok_safe]] = cand[ok_safe], a[ok_safe]
                    found[np.nonzero(ok)[0][ok_safe]] = True
                for i in bad[~found]:  # no successor is safe: the rescue search, one state at a time (rare)
                    rescued = self._rescue(*(z[i] for z in state))
                    if rescued is not None:
                        part[i], action[i] = rescued
        part = np.where(has, part, -1)
        if apply_filter and self._refine is not None:
            action = self._refine(c1, theta1, dtheta1, r1, t, part, action)
        return part.reshape(shape), action.reshape(*shape, 3)

    def _one(self, c1: int, theta1: float, dtheta1: float, r1: float, dr1: float, t: float, apply_filter: bool):
        """``__call__`` of one state, the same arithmetic without the batch's bookkeeping: the chosen expert's actor
        and the filter's nearest-first search (``one_state.OneStateFilter``)."""
        x = np.zeros(self.n_parts + 4)
        x[c1] = 1.0
        x[self.n_parts:] = (np.array([theta1, r1, dr1, dtheta1]) - self._mid) / self._half
        succ = self._succ[c1]
        v = self.values(x).tolist()
        part = max(succ, key=v.__getitem__) if succ else 0  # the first of equal maxima, as argmax
        action, safe = self._one_action(x, c1, dtheta1, theta1, r1, t, part, apply_filter)
        has = bool(succ)
        if has and not safe and apply_filter and self._fallback:
            for cand in sorted(succ, key=lambda e: -v[e]):  # successors by value, best first (stable, as argsort)
                if cand != part:
                    a, ok = self._one_action(x, c1, dtheta1, theta1, r1, t, cand, True)
                    if ok:
                        part, action = cand, a
                        break
            else:  # no successor is safe: the rescue search
                rescued = self._rescue(c1, theta1, dtheta1, r1, t)
                if rescued is not None:
                    part, action = rescued
        if has and apply_filter and self._one_refine is not None:
            a_t, a_d, a_r = (float(x) for x in action)
            action = np.array([*self._one_refine(c1, theta1, dtheta1, r1, t, int(part), a_t, a_d, a_r), a_r])
        return np.asarray(part if has else -1), action

    def _rescue(self, c1, theta1, dtheta1, r1, t) -> tuple[int, np.ndarray] | None:
        """The fallback's last resort where no successor's filtered action is safe (the JAX policy's
        ``mace._rescue``): each successor's whole box on the rescue grid in one contact phase; of the safe candidates
        the one of the highest one-step value, its reward where the model ends the fall there, else min(reward,
        max_j V_j(s')), the first of equal maxima in grid order. Returns (part, action (3,)), or None where no
        candidate is safe. The phases come from ``one_state.OneStateRescue`` (the safe candidates only)."""
        c1, theta1, dtheta1, r1, t = int(c1), float(theta1), float(dtheta1), float(r1), float(t)
        if not self._succ[c1]:
            return None
        if dtheta1 <= 0:  # the fall is already over: every candidate is safe and done, of reward 1: the first
            return self._rescuer.action(c1, 0)
        stop, (flat, impulse, done, (th, dth, r, dr)) = self._rescuer.landings(c1, theta1, dtheta1, r1, t)
        # A candidate that stops in the free phase scores 1, the highest reward; the landings score their reward where
        # the fall ends, else min(reward, V(s')): the critics run on the next states of those that go on, best reward
        # first, until none left can reach the best score (a score is at most its reward).
        best = 1.0 if stop >= 0 else -np.inf
        rew = 1.0 / (1.0 + impulse)
        score = np.where(done, rew, -np.inf)
        if len(score):
            best = max(best, float(score.max()))
        go_on = np.flatnonzero(~done)
        go_on = go_on[np.argsort(-rew[go_on], kind="stable")]
        g = self._rescuer.grid(c1)
        for k in range(0, len(go_on), RESCUE_CRITIC_CHUNK):
            rows = go_on[k : k + RESCUE_CRITIC_CHUNK]
            if rew[rows[0]] < best:
                break
            parts = g.succ[flat[rows] // g.per_part]
            x = np.zeros((len(rows), self.n_parts + 4))  # features(parts, th, dth, r, dr) of the next states
            x[np.arange(len(rows)), parts] = 1.0
            x[:, self.n_parts:] = (np.array([th[rows], r[rows], dr[rows], dth[rows]]).T - self._mid) / self._half
            v_next = np.max(np.where(self.successors[parts][:, : self.n_experts], self.values(x), -np.inf), -1)
            score[rows] = np.minimum(rew[rows], v_next)
            best = max(best, float(score[rows].max()))
        i = int(np.argmax(score)) if len(score) else -1
        if i >= 0 and np.isfinite(score[i]) and (stop < 0 or score[i] > 1.0 or (score[i] == 1.0 and flat[i] < stop)):
            return self._rescuer.action(c1, int(flat[i]))
        return self._rescuer.action(c1, stop) if stop >= 0 else None

    def _unit(self, raw):
        """Actor outputs -> their place in the box, in [0, 1] (``mace.unit_action``)."""
        if self.actor_gain == 1.0:
            return (np.tanh(raw) + 1.0) / 2.0
        return np.clip((self.actor_gain * np.tanh(raw) + 1.0) / 2.0, 0.0, 1.0)

    def _one_action(self, x, c1, dtheta1, theta1, r1, t, part, apply_filter: bool) -> tuple[np.ndarray, bool]:
        """``_action`` of one state: expert ``part``'s action (3,) and whether it is safe."""
        h = x
        *hidden, (k, b) = self._actor[part]
        for kh, bh in hidden:
            h = np.tanh(h @ kh + bh)
        lo, hi = self._box[0, c1, part], self._box[1, c1, part]
        action = lo + self._unit(h @ k + b) * (hi - lo)
        if not apply_filter:
            return action, False
        a_t, a_d, a_r = action.tolist()
        theta2, delta, safe = self._one_filter.filter(c1, theta1, dtheta1, r1, t, part, a_t, a_d, a_r)
        return np.array([theta2, delta, a_r]), safe

    def _action(self, state, part, raw, apply_filter: bool) -> tuple[np.ndarray, np.ndarray]:
        """Expert ``part``'s (B,) action from its raw outputs (B, 3), squashed into its box, then filtered; and whether
        it is safe (``ActionFilter.filter``; all False without the filter)."""
        c1, theta1, dtheta1, r1, t = state
        lo, hi = self._box[0, c1, part], self._box[1, c1, part]
        action = lo + self._unit(raw) * (hi - lo)
        if not apply_filter:
            return action, np.zeros(len(part), bool)
        return self.filter.filter(c1, theta1, dtheta1, r1, t, part, action)
