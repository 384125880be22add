"""The fall metrics in numpy: the 20 ms impulse of the 2015 code (docs/body.md), the touch threshold and the tilt
that tells a tumble. ``body.contacts`` and ``body.rollout`` compute the same in JAX, batched; these are the
references they are tested against and what the CPU deployment loop (``sim.loop``) measures with."""

from __future__ import annotations

import math

import numpy as np

WINDOW_S = 0.02
"""The impulse window (s)."""
TOUCH_N = 0.05
"""A part touches the floor when its vertical contact force exceeds this (N)."""
GRAVITY = 9.81
TUMBLE_TILT = math.pi
"""A fall tumbled when the torso turned past this (rad) about any horizontal axis: upside down."""


def window_steps(dt: float) -> int:
    return max(1, int(round(WINDOW_S / dt)))


def step_impulses(forces_total: np.ndarray, mass: float, gravity: float, dt: float) -> np.ndarray:
    """Per-step whole-body impulses max(0, (F - m g) dt) of a force trace (T,) N -> (T,) N s."""
    return np.maximum(0.0, (np.asarray(forces_total) - mass * gravity) * dt)


def window_sums(j: np.ndarray, dt: float) -> np.ndarray:
    """Sums of (T, ...) per-step values over the sliding 20 ms window ending at each step."""
    j = np.asarray(j)
    c = np.concatenate([np.zeros((1, *j.shape[1:])), np.cumsum(j, 0)])
    return c[1:] - c[np.maximum(np.arange(1, len(j) + 1) - window_steps(dt), 0)]


def windowed_impulse(forces_total: np.ndarray, mass: float, gravity: float, dt: float) -> np.ndarray:
    """Reference: the 20 ms sliding-window impulse of a whole-body vertical force trace (T,) N -> (T,) N s."""
    return window_sums(step_impulses(forces_total, mass, gravity, dt), dt)


def tilt_step(up_axis: np.ndarray, forward: np.ndarray, up: np.ndarray, previous: np.ndarray) -> np.ndarray:
    """The torso's tilt (2,) (rad, in the frame (forward, left)), unwrapped from ``previous``: ``rollout.tilt_step``
    in numpy, from the torso's up axis (3,) in the world."""
    f, u = np.asarray(forward, float), np.asarray(up, float)
    h = np.asarray([up_axis @ f, up_axis @ np.cross(u, f)])
    norm = float(np.linalg.norm(h))
    a = math.atan2(norm, float(up_axis @ u))
    last = float(np.linalg.norm(previous))
    if norm > 1e-6:
        e = h / norm
    elif last > 1e-6:
        e = previous / last
    else:
        e = np.asarray([1.0, 0.0])
    near, far = a * e, (a - 2 * math.pi) * e
    return near if np.linalg.norm(near - previous) <= np.linalg.norm(far - previous) else far
