"""Falls rendered headless with MuJoCo's renderer (``MUJOCO_GL=egl`` or ``osmesa``): the side camera that follows the
COM, frames at chosen times, and videos (MP4 through imageio with the ``video`` extra, else an animated GIF)."""

from __future__ import annotations

import pathlib

import mujoco
import numpy as np


def side_camera(forward, distance: float) -> mujoco.MjvCamera:
    """A free camera looking along the lateral axis, square to ``forward`` (3,) (which points to the right in the
    picture), 12 degrees down, ``distance`` m from the point it looks at."""
    fw = np.asarray(forward, float)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    lateral = np.cross([0.0, 0.0, 1.0], fw)  # the camera looks along +lateral: forward points to the right
    cam.azimuth = float(np.degrees(np.arctan2(lateral[1], lateral[0])))
    cam.elevation, cam.distance = -12.0, distance
    return cam


def frames(model: mujoco.MjModel, qpos: np.ndarray, times: np.ndarray, at_s, forward=(0.0, -1.0, 0.0),
           size=(260, 240), distance: float = 0.6, height: float = 0.12) -> list[np.ndarray]:
    """RGB frames (H, W, 3) of the poses ``qpos`` (T, nq) nearest each time of ``at_s`` (s; ``times`` (T,)), seen by
    ``side_camera`` from the COM's ground track at ``height`` m."""
    d = mujoco.MjData(model)
    cam = side_camera(forward, distance)
    out = []
    with mujoco.Renderer(model, size[1], size[0]) as r:
        for t in at_s:
            d.qpos[:] = qpos[int(np.argmin(np.abs(np.asarray(times) - t)))]
            mujoco.mj_forward(model, d)
            cam.lookat[:] = (d.subtree_com[0][0], d.subtree_com[0][1], height)
            r.update_scene(d, camera=cam)
            out.append(r.render())
    return out


def write_video(path: pathlib.Path, model: mujoco.MjModel, qpos, times, forward=(0.0, -1.0, 0.0),
                fps: float = 30.0, slowdown: float = 4.0, size=(480, 400), distance: float = 0.6,
                height: float = 0.12) -> pathlib.Path:
    """A video of a fall ``slowdown`` times slower than real time at ``fps`` frames/s, or of several falls side by
    side (``qpos`` and ``times`` lists of (T, nq) and (T,), e.g. two controllers on the same push): ``path`` with
    its suffix .mp4 where imageio can write MP4 (``pip install fallmace[video]``), else .gif; returns the path
    written."""
    many = isinstance(qpos, (list, tuple))
    qs, ts = (list(qpos), list(times)) if many else ([qpos], [times])
    t0, t1 = min(float(np.asarray(t)[0]) for t in ts), max(float(np.asarray(t)[-1]) for t in ts)
    at = np.arange(t0, t1 + 1e-9, 1.0 / (fps * slowdown))
    panels = [frames(model, q, np.asarray(t), at, forward, size, distance, height) for q, t in zip(qs, ts)]
    images = [np.concatenate(row, 1) for row in zip(*panels)]
    return write_frames(pathlib.Path(path), images, fps)


def write_frames(path: pathlib.Path, images: list[np.ndarray], fps: float) -> pathlib.Path:
    """``images`` (RGB) as an MP4 at ``path`` with the suffix .mp4 (imageio and its ffmpeg), else an animated GIF."""
    try:
        import imageio.v2 as imageio

        mp4 = path.with_suffix(".mp4")
        imageio.mimwrite(mp4, images, fps=fps, macro_block_size=8)
        return mp4
    except Exception:  # noqa: BLE001 - no imageio or no ffmpeg: the GIF needs only Pillow
        from PIL import Image

        gif = path.with_suffix(".gif")
        pics = [Image.fromarray(f).quantize(colors=64) for f in images]  # a grey scene: 64 colours lose little
        pics[0].save(gif, save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0, optimize=True)
        return gif
