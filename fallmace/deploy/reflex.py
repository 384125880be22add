"""The learned fall reflex with numpy alone (no JAX): for deployment on a robot.

    reflex = ReflexSchedule.load("runs/<reflex run>/reflex.npz")
    targets = reflex.targets("one_foot", start_targets, seconds_since_fall)   # (nu,) joint position targets (rad)

The robot holds its stance until it detects a fall (the projected abstract
state is falling: ``fallmace.body.controllers.is_falling``, docs/reflex.md),
then sends ``targets`` with the time since that moment; before the first
keyframe starts they are ``start_targets`` unchanged. ``start_targets`` are
the actuator targets that held the pose when the fall began. A keyframe moves
the robot's sagittal joint groups (``groups`` in the file) by its offsets, as
actuator target offsets measured at the stance's keyframe (``offsets``); the
simulation's controller (``fallmace.body.reflex``) applies the same offsets to
a perturbed start and keeps the groups within the joints' limits.

A bad input raises ``InputError`` (a ``ValueError``; ``InputTypeError`` for a wrong type) naming the input.
"""

from __future__ import annotations

import numpy as np

from fallmace.infra.export_format import read_export
from fallmace.infra.state_domain import InputError, InputTypeError, raise_first_bad, real_array

__all__ = ["REFLEX_FORMAT", "InputError", "InputTypeError", "ReflexSchedule"]

REFLEX_FORMAT = "fallmace-reflex-1"
"""``meta["format"]`` of a ``reflex.npz``; a file with another tag is refused."""


class ReflexSchedule:
    """Each stance's keyframes: ``poses`` (S, K, G) group offsets (rad), ``delays`` (S, K) s, ``offsets`` (S, K, nu)
    actuator target offsets (rad)."""

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict, where: str = "reflex file"):
        if meta.get("format") != REFLEX_FORMAT:
            raise ValueError(f"{where} has format {meta.get('format')!r}, not {REFLEX_FORMAT!r}")
        poses, delays, offsets = (arrays.get(k) for k in ("poses", "delays", "offsets"))
        s, g = len(meta.get("stances", ())), len(meta.get("groups", ()))
        ok = poses is not None and delays is not None and offsets is not None and poses.ndim == 3 \
            and poses.shape[0] == s and poses.shape[2] == g and delays.shape == poses.shape[:2] \
            and offsets.ndim == 3 and offsets.shape[:2] == poses.shape[:2]
        if not ok:
            shapes = {k: None if v is None else v.shape for k, v in (("poses", poses), ("delays", delays),
                                                                     ("offsets", offsets))}
            raise ValueError(f"{where}: arrays {shapes} do not fit {s} stances x K keyframes x {g} groups")
        self.meta, self.poses, self.delays, self.offsets = meta, poses, delays, offsets
        self.stances: list[str] = list(meta["stances"])
        self.starts = np.cumsum(np.maximum(delays, 0.0), axis=1)
        """(S, K) each keyframe's start after the fall's onset (s)."""

    @classmethod
    def load(cls, path) -> ReflexSchedule:
        try:
            arrays, meta = read_export(path)
        except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
            raise ValueError(f"reflex file {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
        return cls(arrays, meta, where=str(path))

    @property
    def action_size(self) -> int:
        return self.offsets.shape[2]

    def targets(self, stance: str, start_targets, seconds_since_fall: float) -> np.ndarray:
        """(nu,) the actuator targets ``seconds_since_fall`` s after the fall was detected (negative: not yet)."""
        if stance not in self.stances:
            raise InputError(f"stance must be one of {self.stances}; got {stance!r}")
        start = real_array(start_targets, "start_targets")
        if start.shape != (self.action_size,):
            raise InputError(f"start_targets must have shape ({self.action_size},); got {start.shape}")
        if not np.all(np.isfinite(start)):
            raise_first_bad(~np.isfinite(start), start, "start_targets", "finite")
        t = real_array(seconds_since_fall, "seconds_since_fall")
        if t.shape != () or not np.isfinite(t):
            raise InputError(f"seconds_since_fall must be one finite number (s); got {t!r}")
        s = self.stances.index(stance)
        k = int(np.sum(float(t) >= self.starts[s])) - 1
        return start.astype(np.float64) + (self.offsets[s, k] if k >= 0 else 0.0)
