"""The exported MACE policy with numpy alone (no JAX): for deployment on a robot.

    policy = Policy.load("runs/<run>/policy.npz")
    part, action = policy(c1, theta1, dtheta1, r1, dr1, t)   # scalars or arrays

``part`` is the next contact body part (index into ``policy.parts``, -1 if c1
has no successor) and ``action`` its (theta2 rad, delta s, rdot m/s), after the
action filter (``fallmace.deploy.action_filter``; ``apply_filter=False`` gives the network's
own action). ``t`` is the time since the fall began (s), used by the filter's
reachability test; its default 0 is the strictest.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from fallmace.deploy.action_filter import ActionFilter
from fallmace.infra.export_format import EXPORT_FORMAT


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

    @classmethod
    def load(cls, path: str | pathlib.Path) -> Policy:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"]))
            arrays = {k: z[k] for k in z.files if k != "__meta__"}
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

    def __call__(self, c1, theta1, dtheta1, r1, dr1=0.0, t=0.0, apply_filter: bool = True):
        """The next contact part (-1: no successor) and its action (..., 3) for states of any batch shape."""
        x = self.features(c1, theta1, dtheta1, r1, dr1)
        c1 = np.asarray(c1, int)
        mask = self.successors[c1][..., : self.n_experts]
        part = np.argmax(np.where(mask, self.values(x), -np.inf), -1)
        raw = np.take_along_axis(self.raw_actions(x), part[..., None, None], -2)[..., 0, :]
        lo = np.stack(np.broadcast_arrays(self.theta2_lo[c1, part], self.delta_range[0], -self.rdot_max), -1)
        hi = np.stack(np.broadcast_arrays(self.theta2_hi[c1, part], self.delta_range[1], self.rdot_max), -1)
        action = lo + (np.tanh(raw) + 1.0) / 2.0 * (hi - lo)
        if apply_filter:
            action = self.filter.nearest_feasible(c1, theta1, dtheta1, r1, t, part, action)
        return np.where(mask.any(-1), part, -1), action
