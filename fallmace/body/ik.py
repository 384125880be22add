"""Inverse kinematics of the stopper triangle: a pose whose (r1, r2, theta2) for contact c1 -> c2 hits a target.

The abstract action fixes, at the stopper's impact, the pivot-to-COM length
r1, the COM-to-tip length r2 and the stopper angle theta2 between the rod's
extension and the COM->tip segment (the kinematic tables' triple). The fall
itself rotates the body about the pivot, so a pose that has the triple places
the COM and the stopper tip where the abstract model puts them.

The pose is searched over the sagittal joint groups of the robot's feasibility
sampler (``robot.toml``: hip pitch, knee, ankle pitch per leg; shoulder and
elbow shared by both arms), the other joints held at the stance pose, by damped
least squares on MJX kinematics with a pull toward the reference pose in the
null space; every iterate is clipped to the joints' limits.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from fallmace.body.scene import Scene

# Residual scales: a target is reached when every scaled residual is below 1.
TOLERANCE = np.array([0.005, 0.005, 0.03])  # m, m, rad


@dataclasses.dataclass(frozen=True, eq=False)
class Kinematics:
    """The IK's static pieces (numpy)."""

    group_qposadr: np.ndarray
    """(G, J) qpos addresses of each group's joints (padded with -1)."""
    group_sign: np.ndarray
    """(G, J) each joint's angle is its group's value times this (+-1; ``FeasibilitySampler.joint_signs``)."""
    lo: np.ndarray
    """(G,) lower limit of each group (the tightest of its joints)."""
    hi: np.ndarray
    actuator_qposadr: np.ndarray
    """(nu,) qpos address of each actuator's joint."""
    moves_hands: np.ndarray
    """(G,) bool: the group's joints move the hands (an arm group), not the legs or the torso."""
    extended: np.ndarray
    """(G,) the value of each arm group that extends the arm (the farthest hand from the shoulder, derived from the
    MJCF); NaN for groups that do not bend the arm (the legs; the shoulder, which turns it without stretching it)."""
    hands: int
    """Index of the ``hands`` body part (-1: the robot has none)."""
    brace: bool
    """Brace the arms for a hand contact: while the hands are the stopper being prepared, the IK's null-space
    reference extends the arms (``extended``), so that the impact goes along the bones rather than into the elbow
    servos (``reference``)."""


def _moves(m, joint: int, site: int) -> bool:
    """Whether ``joint`` lies on the kinematic chain from the root to ``site``."""
    body, target = int(m.jnt_bodyid[joint]), int(m.site_bodyid[site])
    while target > 0 and target != body:
        target = int(m.body_parentid[target])
    return target == body


def _extended(m, groups, signs, arms, hand_sites, base_qpos, lo, hi, n: int = 121) -> np.ndarray:
    """(G,) per arm group the value (on an n-point grid of its range, the rest at ``base_qpos``) that puts the hands
    farthest from their shoulders (the root-most arm joint's anchor); NaN where the distance does not change."""
    import mujoco

    d = mujoco.MjData(m)
    out = np.full(len(groups), np.nan)
    arm_joints = [m.joint(j).id for g, a in zip(groups, arms) if a for j in g]
    # Per hand site, the root-most arm joint on its chain (the shoulder): its anchor is where the reach is measured.
    shoulders = [min((j for j in arm_joints if _moves(m, j, int(s))), key=lambda j: _depth(m, int(m.jnt_bodyid[j])))
                 for s in hand_sites]
    for i, (g, sg, arm) in enumerate(zip(groups, signs, arms)):
        if not arm:
            continue
        grid = np.linspace(lo[i], hi[i], n)
        reach = []
        for v in grid:
            d.qpos[:] = base_qpos
            for j, s in zip(g, sg):
                d.qpos[m.joint(j).qposadr[0]] = s * v
            mujoco.mj_kinematics(m, d)
            reach.append(sum(np.linalg.norm(d.site_xpos[s] - d.xanchor[r]) for s, r in zip(hand_sites, shoulders)))
        reach = np.asarray(reach)
        if reach.max() - reach.min() > 1e-4:
            out[i] = grid[int(np.argmax(reach))]
    return out


def _depth(m, body: int) -> int:
    depth = 0
    while body > 0:
        body, depth = int(m.body_parentid[body]), depth + 1
    return depth


def make_kinematics(scene: Scene, brace: bool = False) -> Kinematics:
    """The IK's static pieces of ``scene``; ``brace``: ``Kinematics.brace``."""
    m = scene.mj_model
    from fallmace.model.feasibility import group_range

    groups, signs = scene.spec.sampler.joint_groups, scene.spec.sampler.joint_signs
    width = max(len(g) for g in groups)
    adr = np.full((len(groups), width), -1, np.int32)
    sign = np.ones((len(groups), width))
    lo, hi = np.zeros(len(groups)), np.zeros(len(groups))
    for i, (g, sg) in enumerate(zip(groups, signs)):
        adr[i, : len(g)] = [m.joint(n).qposadr[0] for n in g]
        sign[i, : len(g)] = sg
        lo[i], hi[i] = group_range(m, g, sg)
    act = np.asarray([m.jnt_qposadr[m.actuator_trnid[a, 0]] for a in range(m.nu)], np.int32)
    names = scene.spec.part_names
    hand_sites = scene.part_sites[names.index("hands")] if "hands" in names else np.zeros(0, np.int32)
    arms = np.asarray([any(_moves(m, m.joint(n).id, int(s)) for n in g for s in hand_sites) for g in groups], bool)
    extended = _extended(m, groups, signs, arms, hand_sites, np.asarray(scene.stance_qpos)[0], lo, hi)
    return Kinematics(group_qposadr=adr, group_sign=sign, lo=lo, hi=hi, actuator_qposadr=act, moves_hands=arms, extended=extended,
                      hands=names.index("hands") if "hands" in names else -1, brace=brace)


def pose(kin: Kinematics, base_qpos, z) -> jax.Array:
    """qpos (nq,) with the groups' joints set to z (G,), the root upright at the origin."""
    q = jnp.asarray(base_qpos).at[:7].set(jnp.asarray([0, 0, 0, 1, 0, 0, 0], jnp.float32))
    adr = jnp.asarray(kin.group_qposadr)
    values = z[:, None] * jnp.asarray(kin.group_sign, z.dtype)
    return q.at[jnp.where(adr >= 0, adr, q.shape[0])].set(values, mode="drop")


def group_values(kin: Kinematics, qpos) -> jax.Array:
    """(G,) the group values of a pose (each group's first joint)."""
    return jnp.asarray(qpos)[jnp.asarray(kin.group_qposadr[:, 0])]


def reference(kin: Kinematics, base_qpos, c2) -> jax.Array:
    """(G,) the IK's null-space reference while preparing stopper ``c2``: the pose the fall started from, with the
    arms extended when the hands are the stopper and ``kin.brace`` is set."""
    z_ref = group_values(kin, base_qpos)
    if not kin.brace or kin.hands < 0:
        return z_ref
    ext = jnp.asarray(np.nan_to_num(kin.extended), z_ref.dtype)
    return jnp.where(jnp.asarray(np.isfinite(kin.extended)) & (c2 == kin.hands), ext, z_ref)


def triple(scene: Scene, kin: Kinematics, base_qpos, z, c1, c2) -> jax.Array:
    """(r1, r2, theta2 in [0, 2 pi)) of edge c1 -> c2 in the pose z."""
    m = scene.kin_model
    d = mjx.kinematics(m, mjx.make_data(m).replace(qpos=pose(kin, base_qpos, z)))
    mass = m.body_mass
    com = (mass[:, None] * d.xipos).sum(0) / mass.sum()
    sites = jnp.asarray(scene.part_sites)
    p1, p2 = d.site_xpos[sites[c1]].mean(0), d.site_xpos[sites[c2]].mean(0)
    fw, up = jnp.asarray(scene.forward, com.dtype), jnp.asarray(scene.up, com.dtype)
    sag = lambda v: jnp.stack([v @ fw, v @ up])  # noqa: E731
    rod, stopper = sag(com - p1), sag(p2 - com)
    theta2 = jnp.mod(jnp.arctan2(stopper[0], stopper[1]) - jnp.arctan2(rod[0], rod[1]), 2 * jnp.pi)
    return jnp.stack([jnp.linalg.norm(rod), jnp.linalg.norm(stopper), theta2])


def _residual(scene, kin, base_qpos, z, c1, c2, target):
    t = triple(scene, kin, base_qpos, z, c1, c2)
    e = t - target
    e = e.at[2].set(jnp.mod(e[2] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    return e / jnp.asarray(TOLERANCE, e.dtype)


def ik_step(scene: Scene, kin: Kinematics, base_qpos, z, c1, c2, target, z_ref, damping=1.0, null_gain=0.05, max_step=0.15):
    """One damped-least-squares step from z toward the target triple. Returns (z, scaled residual before the step)."""
    f = lambda x: _residual(scene, kin, base_qpos, x, c1, c2, target)  # noqa: E731
    e, jac = f(z), jax.jacfwd(f)(z)
    jjt = jac @ jac.T + damping**2 * jnp.eye(3, dtype=z.dtype)
    dz = -jac.T @ jnp.linalg.solve(jjt, e)
    pinv_j = jac.T @ jnp.linalg.solve(jjt, jac)
    dz = dz + null_gain * (jnp.eye(z.shape[0], dtype=z.dtype) - pinv_j) @ (z_ref - z)
    dz = jnp.clip(dz, -max_step, max_step)
    z_new = jnp.clip(z + dz, jnp.asarray(kin.lo, z.dtype), jnp.asarray(kin.hi, z.dtype))
    return jnp.where(jnp.isfinite(z_new), z_new, z), e


def solve(scene: Scene, kin: Kinematics, base_qpos, c1, c2, target, z0=None, iterations: int = 60):
    """IK to convergence: (z (G,), reached: every residual within TOLERANCE, scaled residual (3,)).

    An unreachable target gives the closest pose found (within the joint limits), ``reached`` False.
    """
    z_ref = group_values(kin, base_qpos)
    z = z_ref if z0 is None else z0

    def body(_, z):
        return ik_step(scene, kin, base_qpos, z, c1, c2, target, z_ref)[0]

    z = jax.lax.fori_loop(0, iterations, body, z)
    e = _residual(scene, kin, base_qpos, z, c1, c2, target)
    return z, jnp.all(jnp.abs(e) < 1.0), e


def actuator_targets(kin: Kinematics, base_qpos, z) -> jax.Array:
    """(nu,) position targets of the actuators for the pose z."""
    return pose(kin, base_qpos, z)[jnp.asarray(kin.actuator_qposadr)]
