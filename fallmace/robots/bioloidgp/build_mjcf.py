"""Write ``bioloidgp.xml`` from the authors' URDF (``source/BioloidGP.URDF``).

Run from anywhere: ``python fallmace/robots/bioloidgp/build_mjcf.py``. The library never
runs this file; it reads the MJCF it writes. The link tree, joint frames and
axes, masses, COMs and full inertia tensors come from the URDF through MuJoCo's
own URDF importer; this script adds what the URDF does not have:

* a free joint on the torso, joint damping 0.15 and position actuators
  (kp 60, kv 1, +-0.75 N m), as in the 2015 DART simulations;
* primitive collision geoms (capsules and spheres; MJX-friendly), touching only
  the floor (no self-collision, as in DART);
* sites at the paper's contact points, a push point and a head accelerometer;
* keyframes of the three stances, with the root lifted so that the lowest
  collision geom just touches the floor (z = 0).

Deviations from the DART simulations, kept on purpose: soft contacts
(solref/solimp) instead of an LCP, primitives instead of mesh collision, the
floor at z = 0 instead of -0.001, gravity 9.81, and the URDF's 1.077 kg (not
the real robot's 1.6 kg).
"""

from __future__ import annotations

import math
import pathlib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
URDF = HERE / "source" / "BioloidGP.URDF"
OUT = HERE / "bioloidgp.xml"

JOINT_DAMPING = 0.15  # N m s/rad (pydart set_joint_damping(0.15))
KP, KV, TORQUE = 60.0, 1.0, 0.75  # N m/rad, N m s/rad, N m (2015 PD law)
LIMIT = 2.618  # rad, URDF limits (+-150 deg)

# Collision primitives in link frames, fitted to each link's mesh (docs/robot.md). Each entry:
# (geom name, link, type, size, fromto or pos). Capsules take 2 MJX contact
# slots, spheres 1; boxes (4 slots, and unlike CPU MuJoCo when tilted) are avoided.
_TOE_X, _HEEL_X, _EDGE_Y, _EDGE_R, _EDGE_HALF = -0.0453, 0.0417, 0.027, 0.005, 0.0255


def _foot_edge(x: float, z: float) -> tuple[float, ...]:
    return (x, _EDGE_Y, z - _EDGE_HALF, x, _EDGE_Y, z + _EDGE_HALF)


COLLISION = [
    # torso box (c (0, .02185, -.03145), h (.0561, .04435, .05605)) as two stacked
    # capsules along x; the head bump as a capsule along y.
    ("c_chest_upper", "torso", "capsule", 0.0443, (-0.0118, 0.02185, -0.0198, 0.0118, 0.02185, -0.0198)),
    ("c_chest_lower", "torso", "capsule", 0.0443, (-0.0118, 0.02185, -0.0431, 0.0118, 0.02185, -0.0431)),
    ("c_head", "torso", "capsule", 0.0104, (0.0012, -0.0021, 0.03495, 0.0012, 0.0225, 0.03495)),
    ("c_l_thigh", "l_thigh", "capsule", 0.020, (-0.0021, -0.0704, -0.0115, -0.0021, -0.0085, -0.0115)),
    ("c_r_thigh", "r_thigh", "capsule", 0.020, (0.0021, -0.0704, -0.0115, 0.0021, -0.0085, -0.0115)),
    ("c_l_shin", "l_shin", "capsule", 0.021, (-0.0127, 0.010, 0.0103, -0.0127, 0.065, 0.0103)),
    ("c_r_shin", "r_shin", "capsule", 0.021, (0.0127, 0.010, 0.0103, 0.0127, 0.065, 0.0103)),
    ("c_l_ankle", "l_heel", "capsule", 0.020, (-0.0133, -0.0008, 0.0115, -0.0133, 0.0423, 0.0115)),
    ("c_r_ankle", "r_heel", "capsule", 0.020, (-0.0133, -0.0008, -0.0115, -0.0133, 0.0423, -0.0115)),
    ("c_l_toe", "l_foot", "capsule", _EDGE_R, _foot_edge(_TOE_X, -0.0055)),
    ("c_l_heel", "l_foot", "capsule", _EDGE_R, _foot_edge(_HEEL_X, -0.0055)),
    ("c_r_toe", "r_foot", "capsule", _EDGE_R, _foot_edge(_TOE_X, 0.0055)),
    ("c_r_heel", "r_foot", "capsule", _EDGE_R, _foot_edge(_HEEL_X, 0.0055)),
    ("c_l_upperarm", "l_arm", "capsule", 0.021, (0.0008, -0.0514, 0.0044, 0.0008, -0.0105, 0.0044)),
    ("c_r_upperarm", "r_arm", "capsule", 0.021, (-0.0008, -0.0514, 0.0044, -0.0008, -0.0105, 0.0044)),
    ("c_l_forearm", "l_hand", "capsule", 0.0225, (0.0004, -0.092, 0.0125, 0.0004, -0.0115, 0.0125)),
    ("c_r_forearm", "r_hand", "capsule", 0.0225, (-0.0004, 0.0115, -0.0125, -0.0004, 0.092, -0.0125)),
    ("c_l_elbow", "l_hand", "sphere", 0.006, (0.0, 0.04, 0.01)),
    ("c_r_elbow", "r_hand", "sphere", 0.006, (0.0, -0.04, -0.01)),
]

# Contact points of the falling papers (docs/robot.md), link frames.
SITES = [
    ("site_l_toe", "l_foot", (-0.05, 0.025, 0.0)),
    ("site_r_toe", "r_foot", (-0.05, 0.025, 0.0)),
    ("site_l_heel", "l_foot", (0.05, 0.025, 0.0)),
    ("site_r_heel", "r_foot", (0.05, 0.025, 0.0)),
    ("site_l_knee", "l_shin", (0.0, 0.0, 0.0)),
    ("site_r_knee", "r_shin", (0.0, 0.0, 0.0)),
    ("site_l_hand", "l_hand", (0.0, -0.11, 0.01)),
    ("site_r_hand", "r_hand", (0.0, 0.11, -0.01)),
    ("site_l_elbow", "l_hand", (0.0, 0.04, 0.01)),
    ("site_r_elbow", "r_hand", (0.0, -0.04, -0.01)),
    ("site_head", "torso", (0.0, 0.0, 0.03)),
]

# Stances (docs/robot.md; the 2015 code's DART poses, converted): root
# position (x, y), root quaternion (w x y z) and non-zero joint angles (rad).
STANCES = {
    "two_feet": ((0.0, 0.0), (1.0, 0.0, 0.0, 0.0), {}),
    "unbalanced": ((0.0, -0.0424), (0.9900, 0.1409, 0.0, 0.0), {}),
    "one_foot": (
        (0.0, -0.0276),
        (0.9956, 0.0941, 0.0, 0.0),
        {"l_hip": 0.3, "l_thigh": 1.2, "l_heel": -0.3, "l_foot": -0.2, "r_hip": -0.1, "r_foot": 0.1},
    ),
}


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(values))


def _import_urdf() -> mujoco.MjSpec:
    text = URDF.read_text().replace("\r", "")
    head_end = text.index(">", text.index("<robot")) + 1
    compiler = (
        f'<mujoco><compiler meshdir="{URDF.parent}" discardvisual="false" '
        'fusestatic="false" balanceinertia="false"/></mujoco>'
    )
    return mujoco.MjSpec.from_string(text[:head_end] + compiler + text[head_end:])


def _urdf_inertials() -> dict[str, tuple[float, np.ndarray, np.ndarray]]:
    """Per link: mass (kg), COM (m) and full inertia (ixx iyy izz ixy ixz iyz)."""
    root = ET.fromstring(URDF.read_text().replace("\r", ""))
    out = {}
    for link in root.iter("link"):
        inertial = link.find("inertial")
        origin = [float(v) for v in inertial.find("origin").get("xyz").split()]
        i = inertial.find("inertia").attrib
        full = [float(i[k]) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")]
        out[link.get("name")] = (float(inertial.find("mass").get("value")), np.array(origin), np.array(full))
    return out


def _body_xml(parent: ET.Element, body: mujoco.MjsBody, inertials, is_root: bool) -> None:
    attrs = {"name": body.name}
    if not is_root:
        attrs |= {"pos": _fmt(body.pos), "quat": _fmt(body.quat)}
    else:
        attrs |= {"pos": "0 0 0.295", "childclass": "bioloidgp"}
    el = ET.SubElement(parent, "body", attrs)
    mass, com, full = inertials[body.name]
    ET.SubElement(el, "inertial", {"pos": _fmt(com), "mass": _fmt(mass), "fullinertia": _fmt(full)})
    if is_root:
        ET.SubElement(el, "freejoint", {"name": "root"})
    for joint in body.joints:
        ET.SubElement(el, "joint", {"name": joint.name, "axis": _fmt(joint.axis)})
    ET.SubElement(el, "geom", {"class": "visual", "mesh": body.name})
    for name, link, kind, size, where in COLLISION:
        if link == body.name:
            key = "fromto" if kind == "capsule" else "pos"
            ET.SubElement(el, "geom", {"name": name, "class": "collision", "type": kind, "size": _fmt(size), key: _fmt(where)})
    for name, link, pos in SITES:
        if link == body.name:
            ET.SubElement(el, "site", {"name": name, "pos": _fmt(pos)})
    if is_root:
        ET.SubElement(el, "site", {"name": "site_push", "pos": "0 0 0.03", "class": "marker"})
        ET.SubElement(el, "site", {"name": "site_imu", "pos": "0 0 0.03", "class": "marker"})
    child = body.first_body()
    while child is not None:
        _body_xml(el, child, inertials, is_root=False)
        child = body.next_body(child)


def _defaults(root: ET.Element) -> None:
    default = ET.SubElement(root, "default")
    robot = ET.SubElement(default, "default", {"class": "bioloidgp"})
    ET.SubElement(robot, "joint", {"type": "hinge", "range": f"-{LIMIT} {LIMIT}", "limited": "true",
                                   "damping": _fmt(JOINT_DAMPING), "armature": "0"})
    ET.SubElement(robot, "position", {"kp": _fmt(KP), "kv": _fmt(KV), "forcerange": f"-{TORQUE} {TORQUE}",
                                      "ctrlrange": f"-{LIMIT} {LIMIT}"})
    ET.SubElement(robot, "site", {"size": "0.004", "group": "4", "rgba": "1 0.2 0.2 1"})
    visual = ET.SubElement(robot, "default", {"class": "visual"})
    ET.SubElement(visual, "geom", {"type": "mesh", "contype": "0", "conaffinity": "0", "group": "2", "density": "0",
                                   "rgba": "0.62 0.64 0.68 1"})
    collision = ET.SubElement(robot, "default", {"class": "collision"})
    # contype 2 / conaffinity 1 against the floor's 1 / 2: robot-floor contacts only.
    ET.SubElement(collision, "geom", {"contype": "2", "conaffinity": "1", "condim": "3", "group": "3", "density": "0",
                                      "rgba": "0.9 0.5 0.2 0.4"})
    marker = ET.SubElement(robot, "default", {"class": "marker"})
    ET.SubElement(marker, "site", {"size": "0.003", "group": "5", "rgba": "0.2 0.2 1 1"})


def _lowest_collision_z(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    lowest = math.inf
    for g in range(model.ngeom):
        if model.geom_contype[g] != 2:
            continue
        radius, centre, axis = model.geom_size[g, 0], data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)[:, 2]
        half = model.geom_size[g, 1] if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0
        lowest = min(lowest, centre[2] - abs(axis[2]) * half - radius)
    return lowest


def _keyframes(xml: str) -> list[dict[str, str]]:
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    keys = []
    for name, ((x, y), quat, joints) in STANCES.items():
        qpos = np.zeros(model.nq)
        qpos[:3] = (x, y, 0.3)
        qpos[3:7] = np.asarray(quat) / np.linalg.norm(quat)
        for joint, angle in joints.items():
            qpos[model.joint(joint).qposadr[0]] = angle
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        qpos[2] -= _lowest_collision_z(model, data) + 3e-4  # settle 0.3 mm into the floor, as when standing
        ctrl = qpos[model.jnt_qposadr[model.actuator_trnid[:, 0]]]
        keys.append({"name": name, "qpos": _fmt(np.round(qpos, 7)), "ctrl": _fmt(ctrl)})
    return keys


def build() -> str:
    spec = _import_urdf()
    inertials = _urdf_inertials()
    root = ET.Element("mujoco", {"model": "bioloidgp"})
    root.append(ET.Comment(" Generated by build_mjcf.py from source/BioloidGP.URDF (MIT, Sehoon Ha); "
                           "edit the script, not this file. "))
    ET.SubElement(root, "compiler", {"angle": "radian", "meshdir": "source", "autolimits": "true"})
    option = ET.SubElement(root, "option", {"timestep": "0.001", "integrator": "implicitfast", "iterations": "4",
                                            "ls_iterations": "8", "gravity": "0 0 -9.81"})
    ET.SubElement(option, "flag", {"eulerdamp": "disable"})
    _defaults(root)
    asset = ET.SubElement(root, "asset")
    for link in inertials:
        ET.SubElement(asset, "mesh", {"name": link, "file": f"{link}.STL"})
    ET.SubElement(asset, "texture", {"name": "grid", "type": "2d", "builtin": "checker", "width": "256", "height": "256",
                                     "rgb1": "0.82 0.84 0.86", "rgb2": "0.72 0.74 0.76"})
    ET.SubElement(asset, "material", {"name": "grid", "texture": "grid", "texrepeat": "8 8", "reflectance": "0.05"})
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", {"pos": "0.3 0.6 1.5", "dir": "-0.2 -0.4 -1", "directional": "true"})
    ET.SubElement(world, "geom", {"name": "floor", "type": "plane", "size": "0 0 0.05", "material": "grid", "contype": "1",
                                  "conaffinity": "2", "condim": "3", "priority": "1", "friction": "1 0.005 0.0001"})
    ET.SubElement(world, "camera", {"name": "side", "pos": "0.9 -0.15 0.2", "xyaxes": "0 1 0 -0.2 0 1", "mode": "trackcom"})
    _body_xml(world, spec.worldbody.first_body(), inertials, is_root=True)
    actuator = ET.SubElement(root, "actuator")
    for joint in spec.joints:
        ET.SubElement(actuator, "position", {"name": joint.name, "joint": joint.name, "class": "bioloidgp"})
    sensor = ET.SubElement(root, "sensor")
    ET.SubElement(sensor, "accelerometer", {"name": "head_accel", "site": "site_imu"})
    ET.indent(root, space="  ")
    xml = ET.tostring(root, encoding="unicode").replace('meshdir="source"', f'meshdir="{URDF.parent}"')
    keyframe = ET.SubElement(root, "keyframe")
    for key in _keyframes(xml):
        ET.SubElement(keyframe, "key", key)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


if __name__ == "__main__":
    OUT.write_text(build())
    model = mujoco.MjModel.from_xml_path(str(OUT))
    print(f"wrote {OUT.name}: nbody {model.nbody}, nu {model.nu}, mass {model.body_subtreemass[1]:.5f} kg")
