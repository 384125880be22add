"""A robot folder (MJCF + ``robot.toml``) -> the numbers the abstract model needs.

Everything numeric is derived from the MJCF with MuJoCo's forward kinematics:
the mass ``m``, the point-mass inertia ``I`` about the COM in the sagittal plane,
the body-part points, each stance's pivot state ``(c1, theta1, r1)`` and the
reference stopper angles ``theta2_hat(c1, c2)``. Sagittal coordinates are
``(x, y) = (p . forward, p . up)``: ``x`` forward, ``y`` up, angles measured from
the vertical, forward positive.
"""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
import tomllib

import mujoco
import numpy as np

DATA_FILE = "robot.toml"
ROBOTS_DIR = pathlib.Path(__file__).resolve().parent.parent / "robots"


class RobotSpecError(ValueError):
    """A robot folder or its data file is malformed."""


@dataclasses.dataclass(frozen=True)
class BodyPart:
    name: str
    sites: tuple[str, ...]
    """MJCF sites whose mean is the part's contact point."""
    geoms: tuple[str, ...]
    """MJCF collision geoms whose floor contacts are this part's."""
    pivot_only: bool
    """A pivot label only (never a stopper, no expert)."""


@dataclasses.dataclass(frozen=True)
class Stance:
    name: str
    keyframe: str
    contact: int
    """Index of the pivot body part."""
    theta1: float
    """Rod angle from the vertical, forward positive (rad)."""
    r1: float
    """Pivot-to-COM distance (m)."""
    dtheta1_range: tuple[float, float]
    """Range the initial angular velocity of N0 is clipped to (rad/s)."""
    inertia: float
    """Point-mass inertia about the COM in this pose (kg m^2)."""


@dataclasses.dataclass(frozen=True)
class FeasibilitySampler:
    stance: str
    """Stance whose pose holds the joints that are not sampled."""
    range_fraction: float
    """Joints are drawn uniformly in this middle fraction of their range."""
    joint_groups: tuple[tuple[str, ...], ...]
    """Joints drawn together (one shared value per group)."""
    joint_signs: tuple[tuple[float, ...], ...] = ()
    """Per group, +-1 per joint: each joint's angle is the group's value times its sign, so that a group's joints
    mirror each other about the sagittal plane (derived from the MJCF's joint axes; the first joint's is +1)."""
    r_range: tuple[float, float] = (0.05, 0.20)
    """Default lower and upper edges of the tables' r1 and r2 axes (m), where ``TableConfig`` leaves them unset."""


@dataclasses.dataclass(frozen=True, eq=False)
class RobotSpec:
    """A robot as the abstract model sees it. Parts are ordered experts first."""

    name: str
    folder: pathlib.Path
    mjcf_path: pathlib.Path
    model_hash: str
    """sha256 of the MJCF and data file bytes: the key of every derived cache."""
    parts: tuple[BodyPart, ...]
    n_experts: int
    """The first n_experts parts can be stoppers; the rest are pivot-only."""
    successors: np.ndarray
    """(P, P) bool: successors[c1, c2] is an edge of the contact graph."""
    mass: float
    """Total mass m (kg)."""
    inertia: float
    """Point-mass inertia I about the COM, sagittal axis, zero pose (kg m^2)."""
    stances: tuple[Stance, ...]
    theta2_hat: np.ndarray
    """(P, P) reference stopper angle of each pair in its reference pose (rad, wrapped to (-pi, pi])."""
    zero_pose_points: np.ndarray
    """(P, 2) sagittal body-part points relative to the COM in the zero pose (m)."""
    height: float
    """Standing height in the zero pose: lowest to highest collision point (m)."""
    sampler: FeasibilitySampler
    forward: np.ndarray
    up: np.ndarray
    push_scale: float = 1.0
    """Factor on the pushes (N) of the paper's cases and of the default full-body sweep (``robot.toml``'s
    ``push_scale``; the BioloidGP's 1)."""
    camera_distance: float = 0.6
    """Filmstrip camera: distance from the COM's ground track (m)."""
    camera_height: float = 0.12
    """Filmstrip camera: height of the point it looks at (m)."""

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    def part_index(self, name: str) -> int:
        try:
            return self.part_names.index(name)
        except ValueError:
            raise RobotSpecError(f"unknown body part {name!r}; known: {', '.join(self.part_names)}") from None

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int: the contact graph's edges (c1, c2), row-major order."""
        return np.argwhere(self.successors)

    def stance_index(self, name: str) -> int:
        names = [s.name for s in self.stances]
        if name not in names:
            raise RobotSpecError(f"unknown stance {name!r}; known: {', '.join(names)}")
        return names.index(name)

    def load_model(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_path(str(self.mjcf_path))


# ----------------------------------------------------------------------------- kinematics


def sagittal(points: np.ndarray, forward: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> sagittal coordinates (..., 2) = (forward, up)."""
    return np.stack([points @ forward, points @ up], axis=-1)


def angle_from_vertical(v: np.ndarray) -> np.ndarray:
    """Sagittal vectors (..., 2) -> angle from the vertical, forward positive (rad)."""
    return np.arctan2(v[..., 0], v[..., 1])


def wrap_angle(a):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


class PosePoints:
    """Sagittal COM and body-part points of poses, from MuJoCo forward kinematics."""

    def __init__(self, model: mujoco.MjModel, spec_parts, forward, up):
        self.model, self.data = model, mujoco.MjData(model)
        self.forward, self.up = forward, up
        self.site_ids = [[_named_id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in p.sites] for p in spec_parts]

    def __call__(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """qpos (nq,) -> (COM (2,), part points (P, 2)) in sagittal coordinates (m)."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mass = self.model.body_mass
        com = (mass[:, None] * self.data.xipos).sum(0) / mass.sum()
        points = np.stack([self.data.site_xpos[ids].mean(0) for ids in self.site_ids])
        return sagittal(com, self.forward, self.up), sagittal(points, self.forward, self.up)

    def inertia(self, qpos: np.ndarray) -> float:
        """Point-mass inertia of the link COMs about the whole COM, sagittal axis (kg m^2)."""
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        mass = self.model.body_mass
        links = sagittal(self.data.xipos, self.forward, self.up)
        com = (mass[:, None] * links).sum(0) / mass.sum()
        return float((mass * ((links - com) ** 2).sum(-1)).sum())


def stopper_angle(pivot: np.ndarray, com: np.ndarray, tip: np.ndarray) -> np.ndarray:
    """Angle between the pivot->COM rod's extension and the COM->tip stopper, in [0, 2 pi)."""
    return np.mod(angle_from_vertical(tip - com) - angle_from_vertical(com - pivot), 2 * np.pi)


def _named_id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, kind, name)
    if i < 0:
        label = {mujoco.mjtObj.mjOBJ_SITE: "site", mujoco.mjtObj.mjOBJ_GEOM: "geom",
                 mujoco.mjtObj.mjOBJ_JOINT: "joint", mujoco.mjtObj.mjOBJ_KEY: "keyframe"}[kind]
        raise RobotSpecError(f"{DATA_FILE} names {label} {name!r}, which the MJCF does not have")
    return i


def mirror_signs(model: mujoco.MjModel, group, forward: np.ndarray, up: np.ndarray) -> tuple[float, ...]:
    """+-1 per joint of ``group``: the sign that makes its angle turn the joint as the mirror image (about the
    sagittal plane) of the first joint turned by the same value, from the world joint axes in the zero pose."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    lateral = np.cross(up, forward)
    lateral /= np.linalg.norm(lateral)
    axes = [data.xaxis[_named_id(model, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in group]
    mirrored = -(axes[0] - 2 * (axes[0] @ lateral) * lateral)  # an axis is a pseudovector: a mirror flips it
    return tuple(1.0 if k == 0 else (1.0 if a @ mirrored >= 0 else -1.0) for k, a in enumerate(axes))


# ----------------------------------------------------------------------------- loading


def resolve_robot_folder(robot: str | pathlib.Path) -> pathlib.Path:
    """A robot name under ``robots/`` or a path to a robot folder."""
    path = pathlib.Path(robot)
    if not path.is_dir() and (ROBOTS_DIR / str(robot)).is_dir():
        path = ROBOTS_DIR / str(robot)
    if not path.is_dir():
        raise RobotSpecError(f"robot folder {str(robot)!r} not found (neither a folder nor a name under {ROBOTS_DIR.name}/)")
    if not (path / DATA_FILE).is_file():
        raise RobotSpecError(f"robot folder {path} has no {DATA_FILE} (contact parts, stances and contact graph)")
    return path.resolve()


def _require(table: dict, key: str, where: str):
    if key not in table:
        raise RobotSpecError(f"{DATA_FILE}: {where} lacks the key {key!r}")
    return table[key]


def _parse_parts(data: dict) -> tuple[BodyPart, ...]:
    raw = _require(data, "parts", "the file")
    parts = [
        BodyPart(name, tuple(_require(p, "sites", f"[parts.{name}]")), tuple(p.get("geoms", ())),
                 bool(p.get("pivot_only", False)))
        for name, p in raw.items()
    ]
    for p in parts:
        if not p.sites:
            raise RobotSpecError(f"{DATA_FILE}: [parts.{p.name}] needs at least one site")
    # Experts first (file order), pivot-only labels after.
    return tuple([p for p in parts if not p.pivot_only] + [p for p in parts if p.pivot_only])


def _parse_graph(data: dict, parts: tuple[BodyPart, ...]) -> np.ndarray:
    names = [p.name for p in parts]
    graph = _require(data, "graph", "the file")
    succ = np.zeros((len(parts), len(parts)), bool)
    for c1, targets in graph.items():
        if c1 not in names:
            raise RobotSpecError(f"{DATA_FILE}: [graph] has unknown body part {c1!r}; known: {', '.join(names)}")
        for c2 in targets:
            if c2 not in names:
                raise RobotSpecError(f"{DATA_FILE}: [graph] edge {c1} -> {c2}: unknown body part {c2!r}; "
                                     f"known: {', '.join(names)}")
            if parts[names.index(c2)].pivot_only:
                raise RobotSpecError(f"{DATA_FILE}: [graph] edge {c1} -> {c2}: {c2!r} is pivot_only and cannot be a stopper")
            succ[names.index(c1), names.index(c2)] = True
    order = topological_order(succ)
    if order is None:
        raise RobotSpecError(f"{DATA_FILE}: [graph] has a cycle; the contact graph must be acyclic")
    return succ


def topological_order(successors: np.ndarray) -> list[int] | None:
    """Kahn's algorithm: parts ordered so that every edge goes forward; None if cyclic."""
    indegree = successors.sum(0).astype(int)
    ready = [i for i in range(len(indegree)) if indegree[i] == 0]
    order = []
    while ready:
        i = ready.pop(0)
        order.append(i)
        for j in np.flatnonzero(successors[i]):
            indegree[j] -= 1
            if indegree[j] == 0:
                ready.append(int(j))
    return order if len(order) == len(indegree) else None


def _keyframe_qpos(model: mujoco.MjModel, name: str) -> np.ndarray:
    return model.key_qpos[_named_id(model, mujoco.mjtObj.mjOBJ_KEY, name)].copy()


def _zero_qpos(model: mujoco.MjModel) -> np.ndarray:
    return model.qpos0.copy()


def _collision_height(model: mujoco.MjModel, qpos: np.ndarray) -> float:
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    z = []
    for g in np.flatnonzero(model.geom_contype > 0):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        axis = data.geom_xmat[g].reshape(3, 3)[:, 2]
        half = model.geom_size[g, 1] if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE else 0.0
        ext = abs(axis[2]) * half + model.geom_size[g, 0]
        z += [data.geom_xpos[g, 2] - ext, data.geom_xpos[g, 2] + ext]
    return float(max(z) - min(z))


def load_robot(robot: str | pathlib.Path = "bioloidgp") -> RobotSpec:
    """Load a robot folder: a name under ``robots/`` or a path. Raises RobotSpecError."""
    folder = resolve_robot_folder(robot)
    raw = (folder / DATA_FILE).read_bytes()
    try:
        data = tomllib.loads(raw.decode())
    except tomllib.TOMLDecodeError as e:
        raise RobotSpecError(f"{folder / DATA_FILE}: not valid TOML: {e}") from None
    mjcf_path = folder / _require(data, "mjcf", "the file")
    if not mjcf_path.is_file():
        raise RobotSpecError(f"{DATA_FILE}: mjcf {mjcf_path.name!r} not found in {folder}")
    try:
        model = mujoco.MjModel.from_xml_path(str(mjcf_path))
    except ValueError as e:  # MuJoCo's parse and compile errors
        raise RobotSpecError(f"{mjcf_path}: MuJoCo cannot load this MJCF ({' '.join(str(e).split())})") from None
    forward = np.asarray(data.get("forward", [1.0, 0.0, 0.0]), float)
    up = np.asarray(data.get("up", [0.0, 0.0, 1.0]), float)
    forward, up = forward / np.linalg.norm(forward), up / np.linalg.norm(up)

    parts = _parse_parts(data)
    successors = _parse_graph(data, parts)
    names = [p.name for p in parts]
    for p in parts:
        for g in p.geoms:
            _named_id(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    points = PosePoints(model, parts, forward, up)

    stances = []
    for name, s in _require(data, "stances", "the file").items():
        contact = _require(s, "contact", f"[stances.{name}]")
        if contact not in names:
            raise RobotSpecError(f"{DATA_FILE}: [stances.{name}] contact {contact!r} is not a body part; "
                                 f"known: {', '.join(names)}")
        keyframe = s.get("keyframe", name)
        qpos = _keyframe_qpos(model, keyframe)
        com, pts = points(qpos)
        rod = com - pts[names.index(contact)]
        lo, hi = (float(v) for v in _require(s, "dtheta1_range", f"[stances.{name}]"))
        if not 0 <= lo <= hi:
            raise RobotSpecError(f"{DATA_FILE}: [stances.{name}] dtheta1_range must satisfy 0 <= lo <= hi; got {[lo, hi]}")
        stances.append(Stance(name, keyframe, names.index(contact), float(angle_from_vertical(rod)),
                              float(np.hypot(*rod)), (lo, hi), points.inertia(qpos)))
    if not stances:
        raise RobotSpecError(f"{DATA_FILE}: [stances] is empty")

    feas = _require(data, "feasibility", "the file")
    groups = tuple(tuple(g) for g in _require(feas, "joint_groups", "[feasibility]"))
    for group in groups:
        for j in group:
            _named_id(model, mujoco.mjtObj.mjOBJ_JOINT, j)
    r_range = tuple(float(v) for v in feas.get("r_range", FeasibilitySampler.r_range))
    if len(r_range) != 2 or not 0 <= r_range[0] < r_range[1]:
        raise RobotSpecError(f"{DATA_FILE}: [feasibility] r_range must be [lo, hi] with 0 <= lo < hi (m); got {list(r_range)}")
    sampler = FeasibilitySampler(
        stance=_require(feas, "stance", "[feasibility]"),
        range_fraction=float(feas.get("range_fraction", 0.5)),
        joint_groups=groups,
        joint_signs=tuple(mirror_signs(model, g, forward, up) for g in groups),
        r_range=r_range,
    )
    stance_names = [s.name for s in stances]
    for key in ("stance", "reachability_stance"):
        if feas.get(key, sampler.stance) not in stance_names:
            raise RobotSpecError(f"{DATA_FILE}: [feasibility] {key} {feas.get(key)!r} is not a stance; "
                                 f"known: {', '.join(stance_names)}")
    if not 0 < sampler.range_fraction <= 1:
        raise RobotSpecError(f"{DATA_FILE}: [feasibility] range_fraction must be in (0, 1]; got {sampler.range_fraction}")

    # theta2_hat(c1, c2): angles in the reference pose of c1 (its stance, else the fallback).
    fallback = feas.get("reachability_stance", sampler.stance)
    theta2_hat = np.zeros((len(parts), len(parts)))
    for c1 in range(len(parts)):
        ref = next((s for s in stances if s.contact == c1), stances[stance_names.index(fallback)])
        com, pts = points(_keyframe_qpos(model, ref.keyframe))
        theta2_hat[c1] = wrap_angle(stopper_angle(pts[c1], com, pts))

    push_scale = float(data.get("push_scale", 1.0))
    if not 0 < push_scale < 100:
        raise RobotSpecError(f"{DATA_FILE}: push_scale must be in (0, 100); got {push_scale}")
    camera = data.get("camera", {})
    zero = _zero_qpos(model)
    com0, pts0 = points(zero)
    return RobotSpec(
        name=str(data.get("name", folder.name)),
        folder=folder,
        mjcf_path=mjcf_path,
        model_hash=hashlib.sha256(mjcf_path.read_bytes() + raw).hexdigest(),
        parts=parts,
        n_experts=sum(not p.pivot_only for p in parts),
        successors=successors,
        mass=float(model.body_mass.sum()),
        inertia=points.inertia(zero),
        stances=tuple(stances),
        theta2_hat=theta2_hat,
        zero_pose_points=pts0 - com0,
        height=_collision_height(model, zero),
        sampler=sampler,
        forward=forward,
        up=up,
        push_scale=push_scale,
        camera_distance=float(camera.get("distance", 0.6)),
        camera_height=float(camera.get("height", 0.12)),
    )
