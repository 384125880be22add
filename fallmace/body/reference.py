"""CPU MuJoCo twin of an Unplanned pushed fall: the reference that MJX is checked against, and the CPU baseline."""

from __future__ import annotations

import mujoco
import numpy as np

from fallmace.body import contacts, dynamics
from fallmace.body.rollout import GRAVITY, TOUCH_N
from fallmace.body.scene import Scene


def push_cpu(scene: Scene, d: mujoco.MjData, force: float, offset=None) -> None:
    """Set ``d.xfrc_applied`` to a push of ``force`` N along the forward axis at the push site moved by ``offset``
    (3,) m (0 N: none)."""
    f = scene.forward * force
    arm = d.site_xpos[scene.push_site] + (0.0 if offset is None else np.asarray(offset)) - d.xipos[scene.push_body]
    d.xfrc_applied[:] = 0.0
    d.xfrc_applied[scene.push_body] = np.concatenate([f, np.cross(arm, f)])


def cpu_fall(scene: Scene, stance: int, push: float, push_s: float = 0.1, duration_s: float = 1.5, qpos=None, ctrl=None,
             push_offset=None, dyn: dynamics.Perturbation | None = None) -> dict:
    """One Unplanned fall in CPU MuJoCo (float64): max impulse, per-part windows, first touches, force trace, the head
    accelerometer's peak (G).
    ``qpos``/``ctrl``/``push_offset``: a perturbed start (``falls.Starts``'s fields) instead of the keyframe; ``dyn``
    one fall's perturbed dynamics (``body.dynamics``; Unplanned's targets are constant, so its delay changes nothing)."""
    m = scene.mj_model if dyn is None else dynamics.cpu_model(scene, dyn)
    mass = scene.mass if dyn is None else float(dyn.mass)
    d = mujoco.MjData(m)
    d.qpos[:] = scene.stance_qpos[stance] if qpos is None else qpos
    d.ctrl[:] = scene.stance_ctrl[stance] if ctrl is None else ctrl
    mujoco.mj_forward(m, d)
    touching0 = contacts.part_forces_cpu(scene, d) > TOUCH_N
    first = np.full(scene.n_parts + 1, np.inf)
    n = int(round(duration_s / scene.dt))
    totals, shares = np.zeros(n), np.zeros((n, scene.n_parts + 1))
    peak_g = 0.0
    for k in range(n):
        push_cpu(scene, d, push if d.time < push_s else 0.0, push_offset)
        mujoco.mj_step(m, d)
        forces = contacts.part_forces_cpu(scene, d)
        peak_g = max(peak_g, float(np.linalg.norm(d.sensordata[scene.imu_adr: scene.imu_adr + 3])) / GRAVITY)
        totals[k] = forces.sum()
        shares[k] = forces / forces.sum() if forces.sum() > 0 else 0.0
        landed = (forces > TOUCH_N) & ~touching0 & np.isinf(first)
        landed[-1] = False
        first[landed] = d.time
    j = contacts.step_impulses(totals, mass, GRAVITY, scene.dt)
    window = contacts.window_sums(j, scene.dt)
    part_window = contacts.window_sums(j[:, None] * shares, scene.dt)
    return {"max_window_impulse": float(window.max()), "part_window_impulse": part_window.max(0), "first_touch": first,
            "touching0": touching0, "force": totals, "peak_accel_g": peak_g}
