"""The learned fall reflex with numpy alone (no JAX): for deployment on a robot.

    reflex = ReflexSchedule.load("runs/<reflex run>/reflex.npz")
    reached = -1                                  # at each control tick once the fall is detected:
    reached = reflex.keyframe("one_foot", seconds_since_fall, torso_pitch, reached)
    targets = reflex.targets("one_foot", start_targets, reached)   # (nu,) joint position targets (rad)

The robot holds its stance until it detects a fall (the projected abstract
state is falling: ``fallmace.body.controllers.is_falling``, docs/reflex.md),
then, every tick, finds the keyframe reached from the time since that moment
(the stance's ``trigger`` "time"; a file names one trigger for every stance or
one per stance), from the torso's pitch (rad, 0 upright, forward
positive: the IMU's; ``trigger`` "pitch") or from the time since the push
was first sensed (``trigger`` "push"), and sends its targets; before the
first keyframe starts they are ``start_targets`` unchanged. A keyframe once
reached stays reached (pass the last ``reached`` back). ``start_targets`` are
the actuator targets that held the pose when the fall began. A keyframe moves
the robot's sagittal joint groups (``groups`` in the file) by its offsets, as
actuator target offsets measured at the stance's keyframe (``offsets``); the
simulation's controller (``fallmace.reflex.controller``) applies the same offsets to
a perturbed start and keeps the groups within the joints' limits.

A bad input raises ``InputError`` (a ``ValueError``; ``InputTypeError`` for a wrong type) naming the input.
"""

from __future__ import annotations

import numpy as np

from fallmace.infra.export_format import read_export
from fallmace.infra.state_domain import InputError, InputTypeError, raise_first_bad, real_array

__all__ = ["REFLEX_FORMAT", "InputError", "InputTypeError", "ReflexSchedule", "stance_triggers"]

TRIGGERS = ("time", "pitch", "push")
"""What starts each keyframe: the time since the onset (s), the torso's pitch (rad), or the time since the push
began (s; not before the onset); see the module's docstring and ``fallmace.reflex.controller``."""

REFLEX_FORMAT = "fallmace-reflex-1"
"""``meta["format"]`` of a ``reflex.npz``; a file with another tag is refused."""


def stance_triggers(trigger, n_stances: int, where: str = "trigger") -> list[str]:
    """Each of ``n_stances`` stances' trigger from a file's or a config's ``trigger``: one name for every stance, or a
    list of one per stance (a config may write it "pitch,push,push"); refused with a message naming ``where``."""
    if not isinstance(trigger, (str, list, tuple)):
        raise ValueError(f"{where}: trigger must be a name or a list of names; got {trigger!r}")
    names = trigger.split(",") if isinstance(trigger, str) else [str(n) for n in trigger]
    names = [n.strip() for n in names] * (n_stances if len(names) == 1 else 1)
    if len(names) != n_stances or any(n not in TRIGGERS for n in names):
        raise ValueError(f"{where}: trigger must be one of {TRIGGERS}, or one per stance ({n_stances}, in stance "
                         f"order, comma-separated); got {trigger!r}")
    return names


def _finite_scalar(value, name: str, unit: str) -> float:
    """``value`` as one finite float, or ``InputError`` naming ``name``."""
    x = real_array(value, name)
    if x.shape != () or not np.isfinite(x):
        raise InputError(f"{name} must be one finite number ({unit}); got {x!r}")
    return float(x)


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
        self.triggers: list[str] = stance_triggers(meta.get("trigger", "time"), len(self.stances), where)
        """Per stance, what starts its keyframes: "time" (since the fall's onset), "pitch" (the torso's) or "push"
        (the time since the push was first sensed, not before the fall is detected)."""
        self.starts = np.cumsum(np.maximum(delays, 0.0), axis=1)
        """(S, K) each keyframe's start: after the fall's onset (s), the torso pitch (rad), or after the push (s)."""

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

    def _stance(self, stance: str) -> int:
        if stance not in self.stances:
            raise InputError(f"stance must be one of {self.stances}; got {stance!r}")
        return self.stances.index(stance)

    def keyframe(self, stance: str, seconds_since_fall: float, torso_pitch: float | None = None, reached: int = -1,
                 seconds_since_push: float | None = None) -> int:
        """The last keyframe started (-1: none yet) ``seconds_since_fall`` s after the fall was detected (negative:
        not yet), at the torso pitch ``torso_pitch`` (rad; needed by a "pitch" reflex), ``seconds_since_push`` s after
        the push was first sensed (needed by a "push" reflex), ``reached`` the one returned at the tick before."""
        s = self._stance(stance)
        t = _finite_scalar(seconds_since_fall, "seconds_since_fall", "s")
        trigger = self.triggers[s]
        if trigger == "time":
            clock = t
        else:  # the keyframes' own clock, read only once the fall is detected (t >= 0)
            name, value, unit, why = (("torso_pitch", torso_pitch, "rad", "start at torso pitches")
                                      if trigger == "pitch" else
                                      ("seconds_since_push", seconds_since_push, "s", "start after the push"))
            if value is None:
                raise InputError(f"{name} ({unit}) is needed: this reflex's keyframes {why}")
            clock = _finite_scalar(value, name, unit)
        begun = (t >= 0.0) & (clock >= self.starts[s])  # "time": starts >= 0, so t >= starts alone decides
        return max(int(reached), int(np.sum(begun)) - 1)

    def targets(self, stance: str, start_targets, reached: int) -> np.ndarray:
        """(nu,) the actuator targets once keyframe ``reached`` has started (``keyframe``; -1: the start targets)."""
        s = self._stance(stance)
        start = real_array(start_targets, "start_targets")
        if start.shape != (self.action_size,):
            raise InputError(f"start_targets must have shape ({self.action_size},); got {start.shape}")
        if not np.all(np.isfinite(start)):
            raise_first_bad(~np.isfinite(start), start, "start_targets", "finite")
        k = int(reached)
        if not -1 <= k < self.offsets.shape[1]:
            raise InputError(f"reached must be in [-1, {self.offsets.shape[1] - 1}]; got {reached!r}")
        return start.astype(np.float64) + (self.offsets[s, k] if k >= 0 else 0.0)
