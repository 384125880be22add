"""Robot state -> abstract state (docs/body.md): the COM about the current contact's point, in the sagittal plane.

With ``x = p . forward`` and ``y = p . up`` and the rod ``v = COM - pivot``:
``r1 = |v|``, ``theta1 = atan2(v_x, v_y)`` (from the vertical, forward positive),
and from the COM velocity ``u`` (the pivot taken at rest):
``dr1 = v . u / r1``, ``dtheta1 = (v_y u_x - v_x u_y) / r1^2``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx

from fallmace.body.scene import Scene
from fallmace.model.abstract import FallState


def part_point(scene: Scene, d: mjx.Data, part) -> jax.Array:
    """World point (3,) of a body part: the mean of its sites."""
    return d.site_xpos[jnp.asarray(scene.part_sites)[part]].mean(0)


def com_and_velocity(scene: Scene, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """Whole-body COM (3,) and its velocity (3,) in the world (m, m/s); ``d`` after forward kinematics and velocities.

    The velocity is the mass-weighted mean of the bodies' COM velocities, each moved from ``cvel``'s reference point
    (the subtree COM of the body's root) to the body's COM: ``v = lin + ang x (xipos - subtree_com[root])``; MuJoCo's
    ``subtree_linvel[0]`` (``mj_subtreeVel``) is the same sum, and only public fields of both backends are read."""
    mass = jnp.asarray(scene.mj_model.body_mass, d.cvel.dtype)
    ref = d.subtree_com[jnp.asarray(scene.mj_model.body_rootid)]
    vel = d.cvel[:, 3:] + jnp.cross(d.cvel[:, :3], d.xipos - ref)
    return d.subtree_com[0], (mass[:, None] * vel).sum(0) / mass.sum()


def sagittal(scene: Scene, p) -> jax.Array:
    """World vectors (..., 3) -> (..., 2) (forward, up)."""
    return jnp.stack([p @ jnp.asarray(scene.forward, p.dtype), p @ jnp.asarray(scene.up, p.dtype)], -1)


def project(scene: Scene, d: mjx.Data, contact, t=None) -> FallState:
    """The abstract state of a robot state ``d`` pivoting on body part ``contact`` (``t`` defaults to d.time)."""
    com, vel = com_and_velocity(scene, d)
    v = sagittal(scene, com - part_point(scene, d, contact))
    u = sagittal(scene, vel)
    r1 = jnp.linalg.norm(v)
    theta1 = jnp.arctan2(v[0], v[1])
    dr1 = (v @ u) / r1
    dtheta1 = (v[1] * u[0] - v[0] * u[1]) / r1**2
    f = jnp.float32
    return FallState(c1=jnp.asarray(contact, jnp.int32), theta1=theta1.astype(f), dtheta1=dtheta1.astype(f), r1=r1.astype(f),
                     dr1=dr1.astype(f), t=jnp.asarray(d.time if t is None else t, f))
