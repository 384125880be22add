"""CPU MuJoCo twin of an Unplanned pushed fall: the reference that MJX is checked against, and the CPU baseline."""

from __future__ import annotations

import mujoco
import numpy as np

from fallmace.body import contacts
from fallmace.body.rollout import GRAVITY, TOUCH_N
from fallmace.body.scene import Scene


def cpu_fall(scene: Scene, stance: int, push: float, push_s: float = 0.1, duration_s: float = 1.5) -> dict:
    """One Unplanned fall in CPU MuJoCo (float64): max impulse, per-part windows, first touches, force trace."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.stance_qpos[stance]
    d.ctrl[:] = scene.stance_ctrl[stance]
    mujoco.mj_forward(m, d)
    touching0 = contacts.part_forces_cpu(scene, d) > TOUCH_N
    first = np.full(scene.n_parts + 1, np.inf)
    n = int(round(duration_s / scene.dt))
    totals, shares = np.zeros(n), np.zeros((n, scene.n_parts + 1))
    f = scene.forward * push
    for k in range(n):
        d.xfrc_applied[:] = 0.0
        if d.time < push_s:
            arm = d.site_xpos[scene.push_site] - d.xipos[scene.push_body]
            d.xfrc_applied[scene.push_body] = np.concatenate([f, np.cross(arm, f)])
        mujoco.mj_step(m, d)
        forces = contacts.part_forces_cpu(scene, d)
        totals[k] = forces.sum()
        shares[k] = forces / forces.sum() if forces.sum() > 0 else 0.0
        landed = (forces > TOUCH_N) & ~touching0 & np.isinf(first)
        landed[-1] = False
        first[landed] = d.time
    window = contacts.windowed_impulse(totals, scene.mass, GRAVITY, scene.dt)
    j = np.maximum(0.0, (totals - scene.mass * GRAVITY) * scene.dt)[:, None] * shares
    c = np.concatenate([np.zeros((1, j.shape[1])), np.cumsum(j, 0)])
    w = contacts.window_steps(scene.dt)
    part_window = c[1:] - c[np.maximum(np.arange(1, n + 1) - w, 0)]
    return {"max_impulse": float(window.max()), "part_impulse": part_window.max(0), "first_touch": first,
            "touching0": touching0, "force": totals}
