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
from fallmace.infra.export_format import EXPORT_FORMAT, read_export
from fallmace.infra.state_domain import InputError, InputTypeError, check_fields

__all__ = ["InputError", "InputTypeError", "Policy"]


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
        self.filter = ActionFilter(arrays, meta)
        self.r_range: tuple[float, float] = (float(self.filter.table_lo[0]), float(self.filter.table_hi[0]))
        """(lo, hi) rod lengths (m) the robot's kinematic tables cover; from an r1 far outside, no stopper lands."""

    @classmethod
    def load(cls, path: str | pathlib.Path) -> Policy:
        arrays, meta = read_export(path)
        return cls(arrays, meta)

    def features(self, c1, theta1, dtheta1, r1, dr1) -> np.ndarray:
        c1 = np.asarray(c1, int)
        onehot = np.eye(self.n_parts)[c1]
        (t_mid, t_half), (r_mid, r_half), (v_mid, v_half), (w_mid, w_half) = self.norm
        cont = np.stack(np.broadcast_arrays((np.asarray(theta1) - t_mid) / t_half, (np.asarray(r1) - r_mid) / r_half,
                                            (np.asarray(dr1) - v_mid) / v_half, (np.asarray(dtheta1) - w_mid) / w_half), -1)
        return np.concatenate([onehot, cont], -1)

    def values(self, x: np.ndarray) -> np.ndarray:
        """(..., n) critic values."""
        k, b = self.critic["shared"]
        h = np.tanh(x @ k + b)
        k, b = self.critic["hidden"]
        h = np.tanh(np.einsum("...i,nio->...no", h, k) + b)
        k, b = self.critic["out"]
        return (np.einsum("...ni,nio->...no", h, k) + b)[..., 0]

    def raw_actions(self, x: np.ndarray) -> np.ndarray:
        """(..., n, 3) unsquashed actor outputs."""
        h = np.broadcast_to(x[..., None, :], (*x.shape[:-1], self.n_experts, x.shape[-1]))
        for name in ("hidden0", "hidden1", "hidden2"):
            k, b = self.actor[name]
            h = np.tanh(np.einsum("...ni,nio->...no", h, k) + b)
        k, b = self.actor["out"]
        return np.einsum("...ni,nio->...no", h, k) + b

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
        JAX policy's ``mace._safe_choice``). Only the states that need it try the other experts."""
        c1, theta1, dtheta1, r1, dr1, t = self.check_inputs(c1, theta1, dtheta1, r1, dr1, t)
        shape = np.broadcast_shapes(*(np.shape(z) for z in (c1, theta1, dtheta1, r1, dr1, t)))
        if 0 in shape:  # an empty batch: nothing to act on
            return np.zeros(shape, np.int64), np.zeros((*shape, 3))
        x = self.features(c1, theta1, dtheta1, r1, dr1)
        mask = self.successors[c1][..., : self.n_experts]
        v = np.where(mask, self.values(x), -np.inf)
        raw = self.raw_actions(x)
        part = np.argmax(v, -1)
        action = self._action(c1, theta1, dtheta1, r1, t, part, raw, apply_filter)
        if apply_filter and self.meta["action_filter"].get("fallback", False):
            b0 = np.broadcast_shapes(np.shape(c1), np.shape(theta1), np.shape(dtheta1), np.shape(r1), np.shape(t))
            b = b0 or (1,)  # one state: a batch of one, squeezed back at the end
            state = [np.broadcast_to(np.asarray(z), b0).reshape(b) for z in (c1, theta1, dtheta1, r1, t)]
            part, action = np.broadcast_to(part, b0).reshape(b).copy(), np.broadcast_to(action, (*b0, 3)).reshape(*b, 3).copy()
            raw = np.broadcast_to(raw, (*b0, *raw.shape[-2:])).reshape(*b, *raw.shape[-2:])
            v = np.broadcast_to(v, (*b0, v.shape[-1])).reshape(*b, v.shape[-1])
            has = np.broadcast_to(mask.any(-1), b0).reshape(b)
            bad = has & ~self.filter.safe(*state, part, action[..., 0], action[..., 1], action[..., 2])
            if bad.any():
                idx = np.nonzero(bad)
                sub = [z[idx] for z in state]
                order = np.argsort(-v[idx], -1, kind="stable")  # experts by value, best first
                found = np.zeros(len(idx[0]), bool)
                for k in range(order.shape[-1]):
                    cand = order[:, k]
                    ok = np.isfinite(np.take_along_axis(v[idx], cand[:, None], -1)[:, 0]) & ~found
                    if not ok.any():
                        continue
                    a = self._action(sub[0], sub[1], sub[2], sub[3], sub[4], cand, raw[idx], True)
                    ok &= self.filter.safe(*sub, cand, a[..., 0], a[..., 1], a[..., 2])
                    rows = tuple(i[ok] for i in idx)
                    part[rows], action[rows] = cand[ok], a[ok]
                    found |= ok
            part, action = part.reshape(b0), action.reshape(*b0, 3)
        return np.where(mask.any(-1), part, -1), action

    def _action(self, c1, theta1, dtheta1, r1, t, part, raw, apply_filter: bool) -> np.ndarray:
        """Expert ``part``'s action from the raw outputs (..., n, 3): squashed into its box, then filtered."""
        raw = np.take_along_axis(raw, np.asarray(part)[..., None, None], -2)[..., 0, :]
        lo = np.stack(np.broadcast_arrays(self.theta2_lo[c1, part], self.delta_range[0], -self.rdot_max), -1)
        hi = np.stack(np.broadcast_arrays(self.theta2_hi[c1, part], self.delta_range[1], self.rdot_max), -1)
        action = lo + (np.tanh(raw) + 1.0) / 2.0 * (hi - lo)
        if apply_filter:
            action = self.filter.nearest_feasible(c1, theta1, dtheta1, r1, t, part, action)
        return action
