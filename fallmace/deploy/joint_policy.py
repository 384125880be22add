"""The exported joint-space (PPO) fall policy with numpy alone (no JAX, no Brax): for deployment on a robot.

    policy = JointPolicy.load("runs/<ppo run>/joint_policy.npz")
    targets = policy.targets(obs, start_targets)   # (nu,) joint position targets (rad)

``obs`` is the observation of ``fallmace.rl.env.observe`` (docs/rl.md gives its
layout), ``start_targets`` the actuator targets that held the robot's pose when
the fall began (rad). The policy is queried every ``policy.control_dt`` s and its
targets held in between.

On a robot, run it with its guards (docs/rl.md, "Guards"), the controller that
``eval.py --full-body --joint-policy`` measures:

    guarded = GuardedJointPolicy(policy, start_targets, start_gravity)   # when the stance is taken
    targets = guarded.targets(obs, t)    # every tick of the robot's loop; t: s since the push was sensed

It holds ``start_targets`` until the torso has tilted ``ONSET_TILT`` from its
stance (``start_gravity``: the IMU's gravity direction in the torso's frame,
the observation's entries 2 nu to 2 nu + 3, read while standing), then queries
the policy every ``control_dt``; once the observation's current contact is a
landing part (``landing_parts``: not a foot; ``filter_from="onset"``: from the
first query on) it low-passes the targets with the time constant
``FILTER_TAU``, and from the policy's training horizon (``horizon_s``) on it
holds the policy's last targets.

A policy trained under a target filter (``policy.filter_tau_s`` > 0) must run
through ``GuardedJointPolicy``, whose filter is then always that one, from the
first query on (part of the policy as trained, whatever ``filter_tau`` and
``filter_from`` say); ``onset_tilt=0`` and ``hold_after_s=float("inf")`` give
that policy without guards.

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

__all__ = ["FILTER_FROM", "FILTER_TAU", "ONSET_TILT", "GuardedJointPolicy", "InputError", "InputTypeError", "JointPolicy"]

JOINT_POLICY_FORMAT = "fallmace-joint-policy-1"
"""``meta["format"]`` of a ``joint_policy.npz``; a file with another tag is refused."""

ONSET_TILT = float(np.radians(5.0))
"""The onset guard's default (rad): the policy acts once the torso has tilted this far from its stance. On the
BioloidGP's sweep the robot stands through a 1 N push with the torso tilting under 2 degrees and falls from every
larger push, tilting past 5 degrees within 0.3 s (docs/rl.md, "Guards")."""

FILTER_TAU = 0.15
"""The target filter's default time constant (s): chosen on the sweep and on 48 randomised falls (seed 7), and
checked on other falls (docs/rl.md, "Guards"; docs/log/rl.md, "Guards" and "The head-cost policy")."""

FILTER_FROM = "landing"
"""When the target filter starts by default: ``"landing"``, once a landing part is the current contact (after the
impacts that the policy times; the fewest head and chest landings), or ``"onset"``, with the policy's first query
(a slower onset motion: about 40% lower head peaks for the head-cost policy, at more impulse and more chest
landings; docs/log/rl.md, "The head-cost policy")."""

FILTER_FROM_CHOICES = ("onset", "landing")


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
        self.filter_tau_s: float = float(meta.get("filter_tau_s") or 0.0)
        """The time constant (s) of the target filter the policy was trained under, from its first query (0: none;
        exports written before it was recorded have none)."""
        self.horizon_s: float | None = meta.get("horizon_s")
        """The training episodes' end (s since the push began; None: not recorded in the export)."""
        self.landing_parts: list[int] | None = meta.get("landing_parts")
        """The body parts whose contact means landed: indices into the observation's contact one-hot (None: not
        recorded in the export)."""
        self.gravity_slice = slice(2 * self.action_size, 2 * self.action_size + 3)
        """Where the observation's gravity direction in the torso's frame lies (after joint angles and velocities)."""
        self.contact_slice: slice | None = None
        """Where the observation's contact one-hot lies (docs/rl.md; None for an export without landing_parts)."""
        if self.landing_parts is not None:
            start = self.gravity_slice.stop + 6 + len(meta["feet"]) + 1  # after gyro, accelerometer, feet, time
            self.contact_slice = slice(start, self.observation_size - 4)  # the abstract state's 4 entries follow
        if self.mean.shape != (meta["observation_size"],) or self.layers[-1][0].shape[1] != 2 * self.action_size:
            raise ValueError("joint-policy export: array shapes disagree with its meta")

    def filter_setting(self, filter_tau: float, filter_from: str) -> tuple[float, str]:
        """(time constant s, start) of the target filter to run: the one the policy was trained under, from its first
        query, where it has one (module docstring); else the guard's ``filter_tau`` and ``filter_from``."""
        return (self.filter_tau_s, "onset") if self.filter_tau_s > 0 else (float(filter_tau), filter_from)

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


class GuardedJointPolicy:
    """One fall's policy with its guards (module docstring; ``fallmace.rl.controller`` in JAX): the start pose until
    the torso has tilted ``onset_tilt`` (rad) from ``start_gravity`` (3,), then the policy's targets, refreshed every
    ``control_dt``, low-passed with the time constant ``filter_tau`` (s; 0 none) from ``filter_from`` (the onset, or
    once landed) and frozen from ``hold_after_s`` (s; default the policy's ``horizon_s``, never without one) on."""

    def __init__(self, policy: JointPolicy, start_targets, start_gravity, onset_tilt: float = ONSET_TILT,
                 hold_after_s: float | None = None, filter_tau: float = FILTER_TAU, filter_from: str = FILTER_FROM):
        self.policy = policy
        self.start = policy._checked(start_targets, "start_targets", policy.action_size, "one per actuator, rad")
        g = real_array(start_gravity, "start_gravity", "GuardedJointPolicy: ", lambda: "a real array (3,)")
        if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) < 1e-6:
            raise InputError(f"GuardedJointPolicy: start_gravity must be 3 finite numbers, not all 0 (the IMU's "
                             f"gravity direction in the torso's frame); got {g!r}")
        if not 0.0 <= onset_tilt < np.pi:
            raise InputError(f"GuardedJointPolicy: onset_tilt must be in [0, pi) rad; got {onset_tilt!r}")
        if not 0.0 <= filter_tau <= 10.0:
            raise InputError(f"GuardedJointPolicy: filter_tau must be in [0, 10] s; got {filter_tau!r}")
        if filter_from not in FILTER_FROM_CHOICES:
            raise InputError(f"GuardedJointPolicy: filter_from must be one of {FILTER_FROM_CHOICES}; got {filter_from!r}")
        if filter_tau > 0 and filter_from == "landing" and policy.landing_parts is None:
            raise InputError("GuardedJointPolicy: this export names no landing_parts; pass filter_from='onset' or "
                             "filter_tau=0")
        self.filter_tau, self.filter_from = policy.filter_setting(filter_tau, filter_from)
        self.g0 = np.asarray(g, np.float64) / np.linalg.norm(g)
        self.onset_tilt = float(onset_tilt)
        horizon = policy.horizon_s if hold_after_s is None else hold_after_s
        self.hold_after_s = float("inf") if horizon is None else float(horizon)
        self.current = np.broadcast_to(self.start, (policy.action_size,)).copy()
        self.sent = self.current.copy()
        self.active = self.filtering = False
        self.next_query_s = -np.inf
        self.last_t: float | None = None

    def tilt(self, obs) -> float:
        """The angle (rad) between the torso's up axis now (the observation's gravity entries) and at the stance."""
        g = np.asarray(obs, np.float64)[self.policy.gravity_slice]
        return float(np.arccos(np.clip(g @ self.g0 / max(np.linalg.norm(g), 1e-12), -1.0, 1.0)))

    def targets(self, obs, t: float) -> np.ndarray:
        """(nu,) the targets to send at time ``t`` (s since the push was sensed), from the observation ``obs``."""
        obs = self.policy._checked(obs, "obs", self.policy.observation_size, "fallmace.rl.env.observe's layout")
        self.active = self.active or self.tilt(obs) >= self.onset_tilt
        if self.active and t < self.hold_after_s and t >= self.next_query_s:
            self.current = self.policy.targets(obs, self.start)
            self.next_query_s = t + self.policy.control_dt - 1e-9
        if self.filter_tau > 0 and not self.filtering:
            landed = (self.policy.landing_parts is not None
                      and int(np.argmax(obs[self.policy.contact_slice])) in self.policy.landing_parts)
            self.filtering = landed or (self.filter_from == "onset" and self.active)
        if self.filtering:  # only ever set with the filter on; it starts from the targets sent so far
            dt = 0.0 if self.last_t is None else max(t - self.last_t, 0.0)  # a first call: no time has passed
            self.sent = self.sent + (1.0 - np.exp(-dt / self.filter_tau)) * (self.current - self.sent)
        else:
            self.sent = self.current.copy()
        self.last_t = float(t)
        return self.sent.copy()
