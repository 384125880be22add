"""The exported joint-space (PPO) fall policy with numpy alone (no JAX, no Brax): for deployment on a robot.

    policy = JointPolicy.load("runs/<ppo run>/joint_policy.npz")
    targets = policy.targets(obs, start_targets)   # (nu,) joint position targets (rad)

``obs`` is the observation of ``fallmace.rl.env.observe`` (docs/rl.md gives its
layout), ``start_targets`` the actuator targets that held the robot's pose when
the fall began (rad). The policy is queried every ``policy.control_dt`` s and its
targets held in between.

Both must be finite real arrays: ``obs`` with ``policy.observation_size`` entries on its last axis, ``start_targets``
with ``policy.action_size`` (or broadcasting to them). A bad input raises one ``InputError`` (a ``ValueError``;
``InputTypeError``, also a ``TypeError``, for a wrong type) naming the input, its expected shape and the first bad
entry, and no target is returned: the caller must not act on that query (hold the last targets) and fix its
observation.
"""

from __future__ import annotations

import pathlib

import numpy as np

from fallmace.infra.export_format import read_export
from fallmace.infra.state_domain import InputError, InputTypeError, raise_first_bad, real_array

__all__ = ["InputError", "InputTypeError", "JointPolicy"]

JOINT_POLICY_FORMAT = "fallmace-joint-policy-1"
"""``meta["format"]`` of a ``joint_policy.npz``; a file with another tag is refused."""


def swish(x: np.ndarray) -> np.ndarray:
    """x * sigmoid(x), Brax's default activation, computed without overflow."""
    return x * 0.5 * (1.0 + np.tanh(0.5 * x))


class JointPolicy:
    def __init__(self, arrays: dict[str, np.ndarray], meta: dict):
        if meta.get("format") != JOINT_POLICY_FORMAT:
            raise ValueError(f"not a fallmace joint-policy export (format {meta.get('format')!r})")
        self.meta = meta
        self.mean = arrays["obs_mean"].astype(np.float64)
        self.std = arrays["obs_std"].astype(np.float64)
        n = meta["n_layers"]
        self.layers = [(arrays[f"w{i}"].astype(np.float64), arrays[f"b{i}"].astype(np.float64)) for i in range(n)]
        self.observation_size: int = meta["observation_size"]
        self.action_size: int = meta["action_size"]
        self.action_scale: float = meta["action_scale"]
        self.control_dt: float = 1.0 / meta["control_hz"]
        self.obs_clip: float = np.inf if meta.get("obs_clip") is None else float(meta["obs_clip"])
        self.ctrl_lo, self.ctrl_hi = np.asarray(meta["ctrl_range"], np.float64).T
        if self.mean.shape != (meta["observation_size"],) or self.layers[-1][0].shape[1] != 2 * self.action_size:
            raise ValueError("joint-policy export: array shapes disagree with its meta")

    @classmethod
    def load(cls, path: str | pathlib.Path) -> JointPolicy:
        try:
            arrays, meta = read_export(path)
        except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
            raise ValueError(f"joint-policy export {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
        return cls(arrays, meta)

    def action(self, obs) -> np.ndarray:
        """(..., nu) the deterministic action in [-1, 1] (tanh of the Gaussian's mean) for observations (..., O)."""
        obs = self._checked(obs, "obs", self.observation_size, "fallmace.rl.env.observe's layout, docs/rl.md")
        h = np.clip((obs - self.mean) / self.std, -self.obs_clip, self.obs_clip)
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = swish(h)
        return np.tanh(h[..., : self.action_size])

    def targets(self, obs, start_targets) -> np.ndarray:
        """(..., nu) joint position targets (rad): the start pose's targets offset by the action, within range."""
        start = self._checked(start_targets, "start_targets", self.action_size, "one per actuator, rad")
        return np.clip(start + self.action_scale * self.action(obs), self.ctrl_lo, self.ctrl_hi)

    def _checked(self, x, name: str, n: int, what: str) -> np.ndarray:
        """``x`` as a float64 array with ``n`` entries on its last axis (broadcast from 1), all finite; else
        ``InputError`` naming ``name``."""
        x = real_array(x, name, "JointPolicy: ", lambda: f"a real array (..., {n}) ({what})").astype(np.float64)
        if x.ndim == 0 or x.shape[-1] not in (1, n):
            raise InputError(f"JointPolicy: {name} must have {n} entries on its last axis ({what}); got shape {x.shape}")
        finite = np.isfinite(x)
        if not finite.all():
            raise_first_bad(~finite, x, name, "finite", "JointPolicy: ")
        return x
