"""The exported joint-space (PPO) fall policy with numpy alone (no JAX, no Brax): for deployment on a robot.

    policy = JointPolicy.load("runs/<ppo run>/joint_policy.npz")
    targets = policy.targets(obs, start_targets)   # (nu,) joint position targets (rad)

``obs`` is the observation of ``fallmace.rl.env.observe`` (docs/rl.md gives its
layout), ``start_targets`` the actuator targets that held the robot's pose when
the fall began. The policy is queried every ``policy.control_dt`` s and its
targets held in between.
"""

from __future__ import annotations

import pathlib

import numpy as np

from fallmace.infra.export_format import read_export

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
        obs = np.asarray(obs, np.float64)
        if obs.shape[-1] != self.mean.shape[0] or not np.all(np.isfinite(obs)):
            raise ValueError(f"observation must be finite with {self.mean.shape[0]} entries; got shape {obs.shape}")
        h = np.clip((obs - self.mean) / self.std, -self.obs_clip, self.obs_clip)
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = swish(h)
        return np.tanh(h[..., : self.action_size])

    def targets(self, obs, start_targets) -> np.ndarray:
        """(..., nu) joint position targets (rad): the start pose's targets offset by the action, within range."""
        return np.clip(np.asarray(start_targets) + self.action_scale * self.action(obs), self.ctrl_lo, self.ctrl_hi)
