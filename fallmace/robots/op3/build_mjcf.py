"""Write ``op3.xml``, the ROBOTIS OP3 for MJX, from the numbers in this script.

Run from anywhere: ``python fallmace/robots/op3/build_mjcf.py``. The library never
runs this file; it reads the MJCF it writes. The link tree, joint frames and
axes, masses, COMs and principal inertias are those of the ROBOTIS OP3 model in
MuJoCo Menagerie (Apache-2.0, ``SOURCE.md``), copied below as numbers. This
script adds what that model does not have or what MJX needs otherwise:

* joint limits that the real OP3 respects (``LIMITS``, docs/op3.md);
* position actuators with Menagerie's gains and torque limits;
* primitive collision geoms (capsules and spheres) fitted to the links, touching
  only the floor (no self-collision, as for the BioloidGP);
* sites at the contact points of the abstract model, a push point on the back
  of the torso and a head accelerometer;
* keyframes of the three stances, with the root lowered so that the lowest
  collision geom sits 0.3 mm in the floor.

Frames: x forward, y left, z up at the torso; every body frame is a pure
translation of its parent's at zero joint angles (legs straight, arms sideways).
"""

from __future__ import annotations

import math
import pathlib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "op3.xml"

KP, TORQUE = 21.1, 5.0  # N m/rad, N m (Menagerie's position servos)
DAMPING, ARMATURE, FRICTION = 1.084, 0.045, 0.03  # N m s/rad, kg m^2, N m (Menagerie's joints)
CTRL = math.pi  # rad, Menagerie's control range

# Menagerie's tree: (body, parent, pos in parent, joint, axis, mass, COM, inertia quat (w x y z), principal inertia).
BODIES = [
    ("body_link", None, (0, 0, 0.3), None, None, 1.34928, (-0.01501, 0.00013, 0.06582),
     (0.704708, 0.704003, 0.0667707, -0.0575246), (0.00341264, 0.00316574, 0.00296931)),
    ("head_pan_link", "body_link", (-0.001, 0, 0.1365), "head_pan", (0, 0, 1), 0.01176, (0.00233, 0, 0.00823),
     (0.663575, 0.663575, 0.244272, -0.244272), (4.23401e-06, 3.60599e-06, 1.65e-06)),
    ("head_tilt_link", "head_pan_link", (0.01, 0.019, 0.0285), "head_tilt", (0, -1, 0), 0.13631, (0.0023, -0.01863, 0.0277),
     (0.997312, 0.00973825, 0.0726131, -0.00102702), (0.000107452, 8.72266e-05, 4.39413e-05)),
    ("l_sho_pitch_link", "body_link", (-0.001, 0.06, 0.111), "l_sho_pitch", (0, 1, 0), 0.01176, (0, 0.00823, -0.00233),
     (0.244272, 0.663575, 0.244272, 0.663575), (4.23401e-06, 3.60599e-06, 1.65e-06)),
    ("l_sho_roll_link", "l_sho_pitch_link", (0.019, 0.0285, -0.01), "l_sho_roll", (-1, 0, 0), 0.17758,
     (-0.01844, 0.04514, 0.00028), (0.501853, 0.50038, -0.498173, 0.499588), (0.000234742, 0.00022804, 3.04183e-05)),
    ("l_el_link", "l_sho_roll_link", (0, 0.0904, -0.0001), "l_el", (1, 0, 0), 0.04127, (-0.019, 0.07033, 0.0038),
     (0.483289, 0.51617, -0.51617, 0.483289), (6.8785e-05, 6.196e-05, 1.2065e-05)),
    ("r_sho_pitch_link", "body_link", (-0.001, -0.06, 0.111), "r_sho_pitch", (0, -1, 0), 0.01176, (0, -0.00823, -0.00233),
     (-0.244272, 0.663575, -0.244272, 0.663575), (4.23401e-06, 3.60599e-06, 1.65e-06)),
    ("r_sho_roll_link", "r_sho_pitch_link", (0.019, -0.0285, -0.01), "r_sho_roll", (-1, 0, 0), 0.17758,
     (-0.01844, -0.04514, 0.00028), (0.50038, 0.501853, -0.499588, 0.498173), (0.000234742, 0.00022804, 3.04183e-05)),
    ("r_el_link", "r_sho_roll_link", (0, -0.0904, -0.0001), "r_el", (1, 0, 0), 0.04127, (-0.019, -0.07033, 0.0038),
     (0.51617, 0.483289, -0.483289, 0.51617), (6.8785e-05, 6.196e-05, 1.2065e-05)),
    ("l_hip_yaw_link", "body_link", (0, 0.035, 0), "l_hip_yaw", (0, 0, -1), 0.01181, (-0.00157, 0, -0.00774),
     (0.499041, 0.500957, 0.500957, 0.499041), (4.3e-06, 4.12004e-06, 1.50996e-06)),
    ("l_hip_roll_link", "l_hip_yaw_link", (-0.024, 0, -0.0285), "l_hip_roll", (-1, 0, 0), 0.17886,
     (0.00388, 0.00028, -0.01214), (0.502657, 0.490852, 0.498494, 0.507842), (0.000125243, 0.000108598, 4.65693e-05)),
    ("l_hip_pitch_link", "l_hip_roll_link", (0.0241, 0.019, 0), "l_hip_pitch", (0, 1, 0), 0.11543,
     (0.00059, -0.01901, -0.08408), (0.999682, 0.0246915, 0.00447825, -0.002482), (0.000104996, 9.63044e-05, 2.47492e-05)),
    ("l_knee_link", "l_hip_pitch_link", (0, 0, -0.11015), "l_knee", (0, 1, 0), 0.04015, (0, -0.02151, -0.055),
     (1, 0, 0, 0), (3.715e-05, 2.751e-05, 1.511e-05)),
    ("l_ank_pitch_link", "l_knee_link", (0, 0, -0.11), "l_ank_pitch", (0, -1, 0), 0.17886, (-0.02022, -0.01872, 0.01214),
     (0.490852, 0.502657, 0.507842, 0.498494), (0.000125243, 0.000108598, 4.65693e-05)),
    ("l_ank_roll_link", "l_ank_pitch_link", (-0.0241, -0.019, 0), "l_ank_roll", (1, 0, 0), 0.06934,
     (0.02373, 0.01037, -0.0276), (0.0078515, 0.707601, 0.0113965, 0.706477), (0.000115818, 7.87135e-05, 4.03389e-05)),
    ("r_hip_yaw_link", "body_link", (0, -0.035, 0), "r_hip_yaw", (0, 0, -1), 0.01181, (-0.00157, 0, -0.00774),
     (0.499041, 0.500957, 0.500957, 0.499041), (4.3e-06, 4.12004e-06, 1.50996e-06)),
    ("r_hip_roll_link", "r_hip_yaw_link", (-0.024, 0, -0.0285), "r_hip_roll", (-1, 0, 0), 0.17886,
     (0.00388, -0.00028, -0.01214), (0.507842, 0.498494, 0.490852, 0.502657), (0.000125243, 0.000108598, 4.65693e-05)),
    ("r_hip_pitch_link", "r_hip_roll_link", (0.0241, -0.019, 0), "r_hip_pitch", (0, -1, 0), 0.11543,
     (0.00059, 0.01901, -0.08408), (0.999682, -0.0246915, 0.00447825, 0.002482), (0.000104996, 9.63044e-05, 2.47492e-05)),
    ("r_knee_link", "r_hip_pitch_link", (0, 0, -0.11015), "r_knee", (0, -1, 0), 0.04015, (0, 0.02151, -0.055),
     (1, 0, 0, 0), (3.715e-05, 2.751e-05, 1.511e-05)),
    ("r_ank_pitch_link", "r_knee_link", (0, 0, -0.11), "r_ank_pitch", (0, 1, 0), 0.17886, (-0.02022, 0.01872, 0.01214),
     (0.498494, 0.507842, 0.502657, 0.490852), (0.000125243, 0.000108598, 4.65693e-05)),
    ("r_ank_roll_link", "r_ank_pitch_link", (-0.0241, 0.019, 0), "r_ank_roll", (1, 0, 0), 0.06934,
     (0.02373, -0.01037, -0.0276), (-0.0078515, 0.707601, -0.0113965, 0.706477), (0.000115818, 7.87135e-05, 4.03389e-05)),
]

# Joint limits (rad) in the MJCF's own signs: the measured motion ranges of a real OP3 published by ROBOTIS Japan,
# whose sign convention is the opposite of these axes for every joint (ranges negated and swapped); knees bend one
# way only (their reverse bend dropped) and the shoulder pitch is capped at +-150 deg (docs/op3.md).
_D = math.pi / 180
LIMITS = {
    "head_pan": (-135 * _D, 135 * _D), "head_tilt": (-135 * _D, 90 * _D),
    "l_sho_pitch": (-150 * _D, 150 * _D), "r_sho_pitch": (-150 * _D, 150 * _D),
    "l_sho_roll": (-100 * _D, 120 * _D), "r_sho_roll": (-120 * _D, 100 * _D),
    "l_el": (-135 * _D, 135 * _D), "r_el": (-135 * _D, 135 * _D),
    "l_hip_yaw": (-90 * _D, 45 * _D), "r_hip_yaw": (-45 * _D, 90 * _D),
    "l_hip_roll": (-90 * _D, 45 * _D), "r_hip_roll": (-45 * _D, 90 * _D),
    "l_hip_pitch": (-135 * _D, 28 * _D), "r_hip_pitch": (-28 * _D, 135 * _D),
    "l_knee": (0.0, 148 * _D), "r_knee": (-148 * _D, 0.0),
    "l_ank_pitch": (-28 * _D, 110 * _D), "r_ank_pitch": (-110 * _D, 28 * _D),
    "l_ank_roll": (-80 * _D, 90 * _D), "r_ank_roll": (-90 * _D, 80 * _D),
}

# Foot sole (the larger of Menagerie's two boxes per foot, in the ankle-roll frame): x from -0.0395 to 0.0875, y from
# -0.0265 to 0.0515 (left; mirrored right), bottom at z = -0.0305. Two 5 mm capsules run across it at its front and
# back edges, as under the BioloidGP's feet.
_TOE_X, _HEEL_X, _SOLE_Z, _EDGE_R = 0.0875, -0.0395, -0.0305, 0.005
_SOLE_Y, _SOLE_HALF = 0.0125, 0.034  # left sole's centre line and half-width (m)


def _edge(x: float, side: int) -> tuple[float, ...]:
    """fromto of a sole-edge capsule whose front (toe) or back (heel) touches the edge at ``x``; side 1 left, -1 right."""
    axis_x = x - _EDGE_R if x > 0 else x + _EDGE_R
    c, half, z = side * _SOLE_Y, _SOLE_HALF - _EDGE_R, _SOLE_Z + _EDGE_R
    return (axis_x, c - half, z, axis_x, c + half, z)


def _side(name: str, side: int, link: str, kind: str, size: float, where) -> tuple:
    """A left geom or site and its mirror (y -> -y)."""
    flip = lambda p: tuple(v if i % 3 != 1 else side * v for i, v in enumerate(p))  # noqa: E731
    s = "l" if side > 0 else "r"
    return (name.format(s=s), link.format(s=s), kind, size, flip(where))


def _both(name, link, kind, size, where) -> list[tuple]:
    return [_side(name, 1, link, kind, size, where), _side(name, -1, link, kind, size, where)]


# Collision primitives in link frames (docs/op3.md): (name, link, type, size, fromto or pos). Capsules take 2 MJX
# contact slots, spheres 1; the link lines of the legs and arms lie at y = -+0.019 and x = -0.019 of their frames.
COLLISION = [
    ("c_chest_upper", "body_link", "capsule", 0.05, (-0.015, -0.035, 0.09, -0.015, 0.035, 0.09)),
    ("c_chest_lower", "body_link", "capsule", 0.05, (-0.015, -0.035, 0.035, -0.015, 0.035, 0.035)),
    ("c_head", "head_tilt_link", "sphere", 0.042, (0.005, -0.019, 0.03)),
    *_both("c_{s}_thigh", "{s}_hip_pitch_link", "capsule", 0.024, (0.0, -0.019, -0.02, 0.0, -0.019, -0.09)),
    *_both("c_{s}_shin", "{s}_knee_link", "capsule", 0.024, (0.0, -0.019, 0.0, 0.0, -0.019, -0.08)),
    *_both("c_{s}_ankle", "{s}_ank_pitch_link", "capsule", 0.02, (-0.035, -0.019, 0.012, -0.005, -0.019, 0.012)),
    ("c_l_toe", "l_ank_roll_link", "capsule", _EDGE_R, _edge(_TOE_X, 1)),
    ("c_l_heel", "l_ank_roll_link", "capsule", _EDGE_R, _edge(_HEEL_X, 1)),
    ("c_r_toe", "r_ank_roll_link", "capsule", _EDGE_R, _edge(_TOE_X, -1)),
    ("c_r_heel", "r_ank_roll_link", "capsule", _EDGE_R, _edge(_HEEL_X, -1)),
    *_both("c_{s}_upperarm", "{s}_sho_roll_link", "capsule", 0.02, (-0.019, 0.02, 0.0, -0.019, 0.075, 0.0)),
    *_both("c_{s}_forearm", "{s}_el_link", "capsule", 0.02, (-0.019, 0.025, 0.0, -0.019, 0.11, 0.0)),
    *_both("c_{s}_elbow", "{s}_el_link", "sphere", 0.02, (-0.019, 0.0, 0.0)),
]

# Contact points of the abstract model (docs/op3.md), link frames: toes and heels at the sole's front and back
# edges 5 mm above its bottom, knees at the front of the knee axis, elbows at the elbow axis, hands at the
# forearm tips, the head's top front.
def _sites(name: str, link: str, pos) -> list[tuple]:
    """A left site and its mirror: (name, link, pos)."""
    return [(n, lk, p) for n, lk, _, _, p in _both(name, link, "", 0, pos)]


SITES = [
    *_sites("site_{s}_toe", "{s}_ank_roll_link", (_TOE_X, _SOLE_Y, _SOLE_Z + _EDGE_R)),
    *_sites("site_{s}_heel", "{s}_ank_roll_link", (_HEEL_X, _SOLE_Y, _SOLE_Z + _EDGE_R)),
    *_sites("site_{s}_knee", "{s}_knee_link", (0.024, -0.019, 0.0)),
    *_sites("site_{s}_elbow", "{s}_el_link", (-0.019, 0.0, 0.0)),
    *_sites("site_{s}_hand", "{s}_el_link", (-0.019, 0.13, 0.0)),
    ("site_head", "head_tilt_link", (0.035, -0.019, 0.06)),
]
MARKERS = [
    ("site_push", "body_link", (-0.065, 0.0, 0.09)),  # the back of the upper chest capsule
    ("site_imu", "head_tilt_link", (0.005, -0.019, 0.03)),  # the head's centre
]

# Stances (docs/op3.md): joint angles (rad), the sites of the pivot, and the pivot angle theta1 (rad, the COM's
# angle from the vertical about the pivot, forward positive) that the root's forward lean is solved for: the
# BioloidGP's stances' (docs/model.md), so that both robots start their falls alike. Arms hang at the sides.
ARMS = {"l_sho_roll": 1.3, "r_sho_roll": -1.3, "l_el": -0.3, "r_el": 0.3}


def _leg(side: str, hip_flex: float, knee_flex: float) -> dict[str, float]:
    """Joint angles of a leg whose thigh swings forward by ``hip_flex``, whose knee bends by ``knee_flex`` and whose
    foot stays parallel to the torso (rad). The left leg's pitch axes are +y, +y, -y; the right leg's mirrored."""
    sign = 1.0 if side == "l" else -1.0
    return {f"{side}_hip_pitch": -sign * hip_flex, f"{side}_knee": sign * knee_flex,
            f"{side}_ank_pitch": sign * (knee_flex - hip_flex)}


_LEGS = {**_leg("l", 0.3, 0.6), **_leg("r", 0.3, 0.6)}
_TOES = ("site_l_toe", "site_r_toe")
STANCES = {  # name: (joints, pivot sites, theta1 target or None for upright, balanced over the right foot)
    "two_feet": ({**_LEGS, **ARMS}, _TOES, None, False),
    "unbalanced": ({**_LEGS, **ARMS}, _TOES, 0.0786, False),
    "one_foot": ({**_LEGS, **_leg("l", 1.0, 1.2), **ARMS, "l_hip_roll": -0.1}, ("site_r_toe",), 0.0849, True),
}


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(values))


def _body_xml(parent: ET.Element, name: str) -> None:
    _, _, pos, joint, axis, mass, com, iquat, inertia = next(b for b in BODIES if b[0] == name)
    attrs = {"name": name, "pos": _fmt(pos)}
    if joint is None:
        attrs["childclass"] = "op3"
    el = ET.SubElement(parent, "body", attrs)
    ET.SubElement(el, "inertial", {"pos": _fmt(com), "quat": _fmt(iquat), "mass": _fmt(mass), "diaginertia": _fmt(inertia)})
    if joint is None:
        ET.SubElement(el, "freejoint", {"name": "root"})
    else:
        lo, hi = LIMITS[joint]
        ET.SubElement(el, "joint", {"name": joint, "axis": _fmt(axis), "range": _fmt((lo, hi))})
    for gname, link, kind, size, where in COLLISION:
        if link == name:
            key = "fromto" if kind == "capsule" else "pos"
            ET.SubElement(el, "geom", {"name": gname, "class": "collision", "type": kind, "size": _fmt(size), key: _fmt(where)})
    for sname, link, p in SITES:
        if link == name:
            ET.SubElement(el, "site", {"name": sname, "pos": _fmt(p)})
    for sname, link, p in MARKERS:
        if link == name:
            ET.SubElement(el, "site", {"name": sname, "pos": _fmt(p), "class": "marker"})
    for child in (b[0] for b in BODIES if b[1] == name):
        _body_xml(el, child)


def _defaults(root: ET.Element) -> None:
    default = ET.SubElement(root, "default")
    robot = ET.SubElement(default, "default", {"class": "op3"})
    ET.SubElement(robot, "joint", {"type": "hinge", "limited": "true", "damping": _fmt(DAMPING), "armature": _fmt(ARMATURE),
                                   "frictionloss": _fmt(FRICTION)})
    ET.SubElement(robot, "position", {"kp": _fmt(KP), "forcerange": f"-{TORQUE} {TORQUE}", "ctrlrange": _fmt((-CTRL, CTRL))})
    ET.SubElement(robot, "site", {"size": "0.005", "group": "4", "rgba": "1 0.2 0.2 1"})
    collision = ET.SubElement(robot, "default", {"class": "collision"})
    # contype 2 / conaffinity 1 against the floor's 1 / 2: robot-floor contacts only. The collision geoms are also
    # what is drawn (there are no meshes).
    ET.SubElement(collision, "geom", {"contype": "2", "conaffinity": "1", "condim": "3", "group": "1", "density": "0",
                                      "rgba": "0.35 0.37 0.42 1"})
    marker = ET.SubElement(robot, "default", {"class": "marker"})
    ET.SubElement(marker, "site", {"size": "0.004", "group": "5", "rgba": "0.2 0.2 1 1"})


def _lowest_collision_z(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    lowest = math.inf
    for g in range(model.ngeom):
        if model.geom_contype[g] != 2:
            continue
        radius, centre, axis = model.geom_size[g, 0], data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)[:, 2]
        half = model.geom_size[g, 1] if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0
        lowest = min(lowest, centre[2] - abs(axis[2]) * half - radius)
    return lowest


def _com(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    return (model.body_mass[:, None] * data.xipos).sum(0) / model.body_mass.sum()


def _pose(model, data, joints: dict, lean: float, tilt: float) -> np.ndarray:
    """qpos of a stance: the root pitched forward by ``lean`` about +y; the right leg tilted inward by ``tilt`` at
    the hip roll with its foot kept flat by the ankle roll (rad). Forward kinematics left in ``data``."""
    qpos = np.zeros(model.nq)
    qpos[:3] = (0.0, 0.0, 0.3)
    qpos[3:7] = (math.cos(lean / 2), 0.0, math.sin(lean / 2), 0.0)
    for joint, angle in (joints | {"r_hip_roll": -tilt, "r_ank_roll": -tilt}).items():
        qpos[model.joint(joint).qposadr[0]] = angle
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return qpos


def _bisect(f, lo: float, hi: float, n: int = 60) -> float:
    """A root of the increasing ``f`` on [lo, hi]."""
    for _ in range(n):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return (lo + hi) / 2


def _keyframes(xml: str) -> list[dict[str, str]]:
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    keys = []
    for name, (joints, pivot, theta1, balance) in STANCES.items():
        sites = [model.site(s).id for s in pivot]

        def theta(lean, tilt):
            _pose(model, data, joints, lean, tilt)
            v = _com(model, data) - data.site_xpos[sites].mean(0)
            return math.atan2(v[0], v[2])

        def lateral(tilt, lean):  # the COM's lateral offset from the pivot (m); it grows with the tilt
            _pose(model, data, joints, lean, tilt)
            return data.site_xpos[sites].mean(0)[1] - _com(model, data)[1]

        lean = tilt = 0.0
        for _ in range(4 if balance else 1):  # alternate: the COM over the right foot, then theta1
            tilt = _bisect(lambda t: lateral(t, lean), 0.0, 0.5) if balance else 0.0
            lean = _bisect(lambda a: theta(a, tilt) - theta1, -0.2, 0.8) if theta1 is not None else 0.0
        qpos = _pose(model, data, joints, lean, tilt)
        qpos[2] -= _lowest_collision_z(model, data) + 3e-4  # settle 0.3 mm into the floor, as when standing
        ctrl = qpos[model.jnt_qposadr[model.actuator_trnid[:, 0]]]
        keys.append({"name": name, "qpos": _fmt(np.round(qpos, 7)), "ctrl": _fmt(ctrl)})
    return keys


def build() -> str:
    root = ET.Element("mujoco", {"model": "op3"})
    root.append(ET.Comment(" Generated by build_mjcf.py from the ROBOTIS OP3 of MuJoCo Menagerie (Apache-2.0, "
                           "SOURCE.md); edit the script, not this file. "))
    ET.SubElement(root, "compiler", {"angle": "radian", "autolimits": "true"})
    option = ET.SubElement(root, "option", {"timestep": "0.001", "integrator": "implicitfast", "iterations": "4",
                                            "ls_iterations": "8", "gravity": "0 0 -9.81"})
    ET.SubElement(option, "flag", {"eulerdamp": "disable"})
    _defaults(root)
    asset = ET.SubElement(root, "asset")
    ET.SubElement(asset, "texture", {"name": "grid", "type": "2d", "builtin": "checker", "width": "256", "height": "256",
                                     "rgb1": "0.82 0.84 0.86", "rgb2": "0.72 0.74 0.76"})
    ET.SubElement(asset, "material", {"name": "grid", "texture": "grid", "texrepeat": "8 8", "reflectance": "0.05"})
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", {"pos": "0.6 -0.3 1.5", "dir": "-0.4 0.2 -1", "directional": "true"})
    ET.SubElement(world, "geom", {"name": "floor", "type": "plane", "size": "0 0 0.05", "material": "grid", "contype": "1",
                                  "conaffinity": "2", "condim": "3", "priority": "1", "friction": "1 0.005 0.0001"})
    ET.SubElement(world, "camera", {"name": "side", "pos": "0.15 -1.2 0.3", "xyaxes": "1 0 0 0 0.2 1", "mode": "trackcom"})
    _body_xml(world, "body_link")
    actuator = ET.SubElement(root, "actuator")
    for body in BODIES[1:]:
        ET.SubElement(actuator, "position", {"name": body[3], "joint": body[3], "class": "op3"})
    sensor = ET.SubElement(root, "sensor")
    ET.SubElement(sensor, "accelerometer", {"name": "head_accel", "site": "site_imu"})
    ET.indent(root, space="  ")
    keyframe = ET.SubElement(root, "keyframe")
    for key in _keyframes(ET.tostring(root, encoding="unicode")):
        ET.SubElement(keyframe, "key", key)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


if __name__ == "__main__":
    OUT.write_text(build())
    model = mujoco.MjModel.from_xml_path(str(OUT))
    print(f"wrote {OUT.name}: nbody {model.nbody}, nu {model.nu}, mass {model.body_subtreemass[1]:.5f} kg")
