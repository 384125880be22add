"""Kinematic feasibility tables of the contact-graph edges (Ha & Liu 2015).

For each edge ``c1 -> c2`` an occupancy grid over ``(r1, r2, theta2)`` marks the
triples that some random pose of the robot reaches: ``r1`` the pivot-to-COM
distance, ``r2`` the COM-to-stopper distance and ``theta2`` the stopper angle
(``robot.stopper_angle``). Poses vary only the sampler's joint groups, uniformly
in the middle of their range, with every other joint at the sampler stance's
pose. The tables are built with MuJoCo forward kinematics and cached on disk
under a key that hashes the MJCF, the data file and the table settings, so that
a changed model rebuilds them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

import mujoco
import numpy as np

from fallmace.config import TableConfig
from fallmace.infra.storage import atomic_savez, cache_root, read_cache
from fallmace.model.robot import PosePoints, RobotSpec, stopper_angle

CACHE_VERSION = 1


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicTables:
    occupancy: np.ndarray
    """(E, r_bins, r_bins, theta2_bins) bool: reached (r1, r2, theta2) cells of each edge."""
    edges: np.ndarray
    """(E, 2) int: (c1, c2) of each table, as ``RobotSpec.edges``."""
    theta2_range: np.ndarray
    """(E, 2): smallest and largest sampled theta2 of each edge (rad), its action range."""
    config: TableConfig
    key: str
    """Cache key: hash of the model, the data file and the table settings."""
    from_cache: bool
    """True when these tables were read from the disk cache."""

    @property
    def sizes(self) -> np.ndarray:
        """(E,) occupied cells per edge."""
        return self.occupancy.reshape(len(self.edges), -1).sum(1)


def resolved(spec: RobotSpec, config: TableConfig) -> TableConfig:
    """``config`` with the r axes' unset edges taken from the robot (``FeasibilitySampler.r_range``)."""
    return config.with_r_range(spec.sampler.r_range)


def cache_key(spec: RobotSpec, config: TableConfig) -> str:
    config = resolved(spec, config)
    payload = json.dumps({"model": spec.model_hash, "tables": dataclasses.asdict(config), "version": CACHE_VERSION},
                         sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def sample_poses(spec: RobotSpec, model: mujoco.MjModel, config: TableConfig) -> np.ndarray:
    """(n_samples, nq) random poses of the sampler's joint groups, the rest at the sampler stance."""
    base = model.key_qpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY,
                                            spec.stances[spec.stance_index(spec.sampler.stance)].keyframe)]
    rng = np.random.default_rng(config.seed)
    qpos = np.tile(base, (config.n_samples, 1))
    for group, signs in zip(spec.sampler.joint_groups, spec.sampler.joint_signs):
        lo, hi = group_range(model, group, signs)
        mid, half = (lo + hi) / 2, spec.sampler.range_fraction * (hi - lo) / 2
        values = rng.uniform(mid - half, mid + half, config.n_samples)
        for name, sign in zip(group, signs):
            qpos[:, model.joint(name).qposadr[0]] = sign * values
    return qpos


def group_range(model: mujoco.MjModel, group, signs) -> tuple[float, float]:
    """The range (rad) of a joint group's shared value: where every joint, times its sign, is within its limits."""
    ranges = [sorted(s * model.joint(j).range) for j, s in zip(group, signs)]
    return max(r[0] for r in ranges), min(r[1] for r in ranges)


def edge_triples(spec: RobotSpec, poses: np.ndarray) -> np.ndarray:
    """(n_samples, E, 3) triples (r1, r2, theta2 in [0, 2 pi)) of every edge in every pose."""
    model = spec.load_model()
    points = PosePoints(model, spec.parts, spec.forward, spec.up)
    edges = spec.edges
    out = np.empty((len(poses), len(edges), 3))
    for i, qpos in enumerate(poses):
        com, pts = points(qpos)
        p1, p2 = pts[edges[:, 0]], pts[edges[:, 1]]
        out[i, :, 0] = np.hypot(*(com - p1).T)
        out[i, :, 1] = np.hypot(*(p2 - com).T)
        out[i, :, 2] = stopper_angle(p1, com, p2)
    return out


def bin_index(value: np.ndarray, lo: float, hi: float, bins: int) -> np.ndarray:
    """Bin of each value on [lo, hi) split in ``bins``; -1 outside."""
    idx = np.floor((value - lo) / (hi - lo) * bins).astype(int)
    return np.where((value >= lo) & (value < hi) & (idx < bins), idx, -1)


def dilate(occupancy: np.ndarray, cells: int) -> np.ndarray:
    """Grow each (E, a, b, c) table's occupied set by ``cells`` along every axis (a cube neighbourhood)."""
    out = occupancy.copy()
    for _ in range(cells):
        for axis in (1, 2, 3):  # one axis after the other: a cube, not a cross
            grown = out.copy()
            for shift in (-1, 1):
                rolled = np.roll(out, shift, axis)
                edge = [slice(None)] * 4
                edge[axis] = 0 if shift == 1 else -1
                rolled[tuple(edge)] = False  # no wrap-around
                grown |= rolled
            out = grown
    return out


def table_bytes(n_edges: int, config: TableConfig) -> int:
    """Peak host memory of ``build_tables`` (bytes, an estimate): the (E, r, r, theta2) occupancy grids with the
    copies that ``dilate`` makes, and the sampled (n_samples, E, 3) edge triples with their bin indices."""
    cells = n_edges * config.r_bins**2 * config.theta2_bins
    return 5 * cells + 8 * config.n_samples * n_edges * 3 * 3


def build_tables(spec: RobotSpec, config: TableConfig = TableConfig()) -> KinematicTables:
    """Build the tables from random poses (no cache)."""
    config = resolved(spec, config)
    model = spec.load_model()
    triples = edge_triples(spec, sample_poses(spec, model, config))
    r1, r2, th = triples[..., 0], triples[..., 1], triples[..., 2]
    i = bin_index(r1, config.r_min, config.r_max, config.r_bins)
    j = bin_index(r2, config.r_min, config.r_max, config.r_bins)
    k = bin_index(th, config.theta2_min, config.theta2_max, config.theta2_bins)
    keep = (th <= np.pi) & (i >= 0) & (j >= 0) & (k >= 0)
    n_edges = len(spec.edges)
    occupancy = np.zeros((n_edges, config.r_bins, config.r_bins, config.theta2_bins), bool)
    edge_of = np.broadcast_to(np.arange(n_edges), keep.shape)
    occupancy[edge_of[keep], i[keep], j[keep], k[keep]] = True
    occupancy = dilate(occupancy, config.dilation)
    theta2_range = np.zeros((n_edges, 2))
    for e in range(n_edges):
        kept = th[keep[:, e], e]
        if kept.size == 0:
            a, b = spec.part_names[spec.edges[e, 0]], spec.part_names[spec.edges[e, 1]]
            raise ValueError(f"edge {a} -> {b}: no sampled pose lies in the table grid; widen TableConfig or the sampler")
        theta2_range[e] = kept.min(), kept.max()
    return KinematicTables(occupancy, spec.edges, theta2_range, config, cache_key(spec, config), from_cache=False)


def load_tables(spec: RobotSpec, config: TableConfig = TableConfig(),
                cache_dir: str | pathlib.Path | None = None) -> KinematicTables:
    """The robot's tables: from the cache when its key matches, else built and cached."""
    config = resolved(spec, config)
    key = cache_key(spec, config)
    path = pathlib.Path(cache_dir or cache_root()) / f"{spec.name}-kinematic-{key[:16]}.npz"
    cached = read_cache(path, key, "kinematic-table")
    shape = (len(spec.edges), config.r_bins, config.r_bins, config.theta2_bins)
    if cached is not None and np.array_equal(cached["edges"], spec.edges) and cached["occupancy"].shape == shape:
        return KinematicTables(cached["occupancy"].astype(bool), spec.edges, cached["theta2_range"], config, key, from_cache=True)
    tables = build_tables(spec, config)
    atomic_savez(path, key=np.asarray(key), edges=tables.edges, occupancy=tables.occupancy, theta2_range=tables.theta2_range)
    return tables
