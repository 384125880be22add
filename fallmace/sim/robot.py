"""A robot folder's model and the indices every fall reads, in numpy: contact parts, push point, torso, IMU, stances.

``robot_indices`` is the one place these are derived from ``robot.toml`` and the MJCF; MJX's scene
(``body.scene.make_scene``) takes them from here, so the CPU loop and MJX read the same geoms, sites and sensors.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from fallmace.model.robot import RobotSpec

PUSH_SITE = "site_push"
IMU_SENSOR = "head_accel"
FLOOR_GEOM = "floor"


@dataclasses.dataclass(frozen=True, eq=False)
class RobotIndices:
    """Static indices of a robot's MuJoCo model (numpy)."""

    geom_part: np.ndarray
    """(ngeom,) int: contact body part of each collision geom, P for a geom of no part ("other"), -1 for the floor."""
    part_sites: np.ndarray
    """(P, S) int site ids of each part's points, padded by repeating the first."""
    push_body: int
    push_site: int
    torso_body: int
    """The body of the free joint (the torso)."""
    imu_adr: int
    """Address of the head accelerometer's 3 values in sensordata."""
    stance_qpos: np.ndarray
    """(n_stances, nq) keyframe poses."""
    stance_ctrl: np.ndarray
    """(n_stances, nu) keyframe position targets."""
    mass: float
    forward: np.ndarray
    up: np.ndarray
    dt: float


def _id(model, kind, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        raise ValueError(f"the MJCF has no {kind.name[6:].lower()} named {name!r}")
    return i


def robot_indices(spec: RobotSpec, m: mujoco.MjModel) -> RobotIndices:
    """The indices of ``spec``'s model ``m`` (contact parts from robot.toml; push site, IMU and floor by name)."""
    geom_part = np.full(m.ngeom, -2, np.int32)
    for g in range(m.ngeom):
        if m.geom_contype[g] or m.geom_conaffinity[g]:
            geom_part[g] = len(spec.parts)  # collides, but belongs to no part unless named below
    for i, part in enumerate(spec.parts):
        if part.pivot_only:
            continue  # its geoms are other parts' (the toes are the two toe capsules)
        for name in part.geoms:
            geom_part[_id(m, mujoco.mjtObj.mjOBJ_GEOM, name)] = i
    geom_part[_id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)] = -1
    geom_part[geom_part == -2] = len(spec.parts)  # visual-only geoms never touch; label them "other"
    n_sites = max(len(p.sites) for p in spec.parts)
    part_sites = np.asarray([[_id(m, mujoco.mjtObj.mjOBJ_SITE, p.sites[min(k, len(p.sites) - 1)]) for k in range(n_sites)]
                             for p in spec.parts], np.int32)
    push_site = _id(m, mujoco.mjtObj.mjOBJ_SITE, PUSH_SITE)
    imu = _id(m, mujoco.mjtObj.mjOBJ_SENSOR, IMU_SENSOR)
    keys = [_id(m, mujoco.mjtObj.mjOBJ_KEY, s.keyframe) for s in spec.stances]
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    if len(free) != 1:
        raise ValueError(f"the MJCF must have one free joint (the floating torso); it has {len(free)}")
    return RobotIndices(geom_part=geom_part, part_sites=part_sites, push_body=int(m.site_bodyid[push_site]),
                        push_site=push_site, torso_body=int(m.jnt_bodyid[free[0]]), imu_adr=int(m.sensor_adr[imu]),
                        stance_qpos=np.asarray(m.key_qpos[keys]), stance_ctrl=np.asarray(m.key_ctrl[keys]),
                        mass=float(m.body_mass.sum()), forward=np.asarray(spec.forward), up=np.asarray(spec.up),
                        dt=float(m.opt.timestep))


def push_direction(forward, up, angle: float) -> np.ndarray:
    """(3,) the horizontal unit vector ``angle`` rad from the robot's forward axis, turning left (about up)."""
    fw, u = np.asarray(forward, float), np.asarray(up, float)
    return np.cos(angle) * fw + np.sin(angle) * np.cross(u, fw)


def part_forces(ix: RobotIndices, m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    """(P + 1,) each part's vertical floor contact force (N; the last entry: geoms of no part), by
    ``mj_contactForce``: what a robot's foot and skin force sensors read."""
    out = np.zeros(ix.part_sites.shape[0] + 1)
    f = np.zeros(6)
    for i in range(d.ncon):
        con = d.contact[i]
        if con.efc_address < 0:
            continue
        mujoco.mj_contactForce(m, d, i, f)
        part = max(ix.geom_part[con.geom1], ix.geom_part[con.geom2])
        out[part] += f[0] * abs(con.frame[2])
    return out
