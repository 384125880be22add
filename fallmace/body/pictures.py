"""Pictures of full-body falls: impulse profiles (matplotlib) and filmstrips (MuJoCo's renderer, headless)."""

from __future__ import annotations

import os
import pathlib

import mujoco
import numpy as np

from fallmace.sim import video

CONTROLLER_COLORS = {"unplanned": "C3", "dp": "C1", "policy": "C0"}


def impulse_profiles(path: pathlib.Path, cases: list[str], traces: dict, window_traces: bool = True) -> None:
    """One panel per case: whole-body vertical floor force and the 20 ms impulse window over time, per controller.

    ``traces[controller]`` holds batched arrays (B, T) 'time', 'force', 'window' with B = len(cases).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(cases), figsize=(4.2 * len(cases), 5.2), dpi=110, sharex=True, squeeze=False)
    for j, case in enumerate(cases):
        for c, tr in traces.items():
            t = np.asarray(tr["time"][j])
            axes[0, j].plot(t, np.asarray(tr["force"][j]), lw=0.8, color=CONTROLLER_COLORS.get(c), label=c)
            axes[1, j].plot(t, np.asarray(tr["window"][j]), lw=1.0, color=CONTROLLER_COLORS.get(c), label=c)
        axes[0, j].set_title(case)
        axes[0, j].set_ylabel("vertical floor force (N)")
        axes[1, j].set_ylabel("impulse, 20 ms window (N s)")
        axes[1, j].set_xlabel("time since the push began (s)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def gl_available() -> tuple[bool, str]:
    """Whether MuJoCo can render headless here (MUJOCO_GL=egl or osmesa), and why not."""
    if os.environ.get("MUJOCO_GL", "") not in ("egl", "osmesa"):
        return False, "set MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa (software) to render filmstrips"
    try:
        m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1 1 0.1' type='plane'/></worldbody></mujoco>")
        with mujoco.Renderer(m, 16, 16) as r:
            r.update_scene(mujoco.MjData(m))
            r.render()
    except Exception as e:  # noqa: BLE001 - any GL failure means no rendering
        return False, f"MuJoCo cannot render with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {type(e).__name__}: {e}"
    return True, ""


def filmstrip(path: pathlib.Path, model: mujoco.MjModel, qpos: np.ndarray, times: np.ndarray, forward=(0.0, -1.0, 0.0),
              every_s: float = 0.1, until_s: float = 1.0, size=(260, 240), distance: float = 0.6,
              height: float = 0.12) -> None:
    """Frames of a fall every ``every_s`` seconds up to ``until_s``, side by side, into one PNG.

    A side camera (looking along the lateral axis, square to ``forward``, which points to the right) at
    ``distance`` metres from the COM's ground track ``height`` metres above the floor, following the COM along the
    floor (``sim.video.frames``).
    """
    from PIL import Image  # matplotlib's dependency

    times = np.asarray(times)
    at = np.arange(times[0], max(times[0], min(times[-1], until_s)) + 1e-9, every_s)
    pics = video.frames(model, qpos, times, at, forward, size, distance, height)
    Image.fromarray(np.concatenate(pics, 1)).save(path)
