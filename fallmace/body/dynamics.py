"""Per-fall perturbations of the robot's dynamics: the real robot is not its MJCF (``config.DynamicsConfig``).

A ``Perturbation`` holds one fall's perturbed model fields; ``rollout.step``
simulates that fall on ``apply(scene.mjx_model, p)``, so under ``vmap`` each
fall of a batch has its own masses, centre of mass, friction, servo gains, joint
damping and armature (the model's other fields stay shared). The action delay
holds each fall's recent targets in a ring: the actuators get the target sent
``delay`` physics steps ago. The impulse meter subtracts the fall's own weight.
"""

from __future__ import annotations

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from fallmace.body.scene import Scene
from fallmace.config import DynamicsConfig


@struct.dataclass
class Perturbation:
    """One fall's dynamics (batched: a leading axis on every field)."""

    body_mass: jax.Array
    """(nbody,) kg."""
    body_inertia: jax.Array
    """(nbody, 3) principal inertia, kg m^2."""
    body_ipos: jax.Array
    """(nbody, 3) the centre of mass in each body's frame (m)."""
    geom_friction: jax.Array
    """(ngeom, 3) sliding, torsional, rolling friction."""
    actuator_gainprm: jax.Array
    """(nu, 10) the position actuators' gains (kp first)."""
    actuator_biasprm: jax.Array
    """(nu, 10) their bias (-kp, -kv)."""
    dof_damping: jax.Array
    """(nv,) N m s / rad."""
    dof_armature: jax.Array
    """(nv,) kg m^2."""
    mass: jax.Array
    """The whole robot's mass (kg): the weight the impulse meter subtracts."""
    delay: jax.Array
    """Physics steps between a target sent and the actuators' receiving it."""
    sent: jax.Array
    """(D + 1, nu) the last D + 1 targets sent (a ring; D the config's largest delay in steps)."""
    k: jax.Array
    """Steps taken (the ring's write position is k mod (D + 1))."""


def delay_steps(cfg: DynamicsConfig, dt: float) -> int:
    """The largest delay in whole physics steps of ``dt`` s."""
    return int(round(cfg.delay_s_max / dt))


def sample(scene: Scene, cfg: DynamicsConfig, key, ctrl0) -> Perturbation:
    """One fall's perturbation (vmap over keys for a batch), the delay ring filled with the targets ``ctrl0`` (nu,)
    that hold the start's pose."""
    m = scene.mj_model
    k = jax.random.split(key, 7)

    def scale(key, shape, r):
        return jax.random.uniform(key, shape, minval=1.0 - r, maxval=1.0 + r)

    s_mass = scale(k[0], (m.nbody,), cfg.mass)
    mass = jnp.asarray(m.body_mass, jnp.float32) * s_mass
    inertia = jnp.asarray(m.body_inertia, jnp.float32) * s_mass[:, None]
    com = jax.random.uniform(k[1], (3,), minval=-cfg.torso_com_m, maxval=cfg.torso_com_m)
    ipos = jnp.asarray(m.body_ipos, jnp.float32).at[scene.torso_body].add(com)
    friction = jnp.asarray(m.geom_friction, jnp.float32)
    if cfg.friction_max > 0:
        mu = jax.random.uniform(k[2], (), minval=cfg.friction_min, maxval=cfg.friction_max)
        friction = friction.at[:, 0].set(mu)  # a contact takes the larger of its two geoms': every geom gets mu
    s_gain = scale(k[3], (m.nu,), cfg.gain)
    gain = jnp.asarray(m.actuator_gainprm, jnp.float32).at[:, 0].multiply(s_gain)
    bias = jnp.asarray(m.actuator_biasprm, jnp.float32).at[:, 1].multiply(s_gain)
    damping = jnp.asarray(m.dof_damping, jnp.float32) * scale(k[4], (m.nv,), cfg.damping)
    armature = jnp.asarray(m.dof_armature, jnp.float32) * scale(k[5], (m.nv,), cfg.armature)
    d = delay_steps(cfg, scene.dt)
    delay = jax.random.randint(k[6], (), 0, d + 1)
    ctrl0 = jnp.asarray(ctrl0, jnp.float32)
    return Perturbation(body_mass=mass, body_inertia=inertia, body_ipos=ipos, geom_friction=friction,
                        actuator_gainprm=gain, actuator_biasprm=bias, dof_damping=damping, dof_armature=armature,
                        mass=mass.sum(), delay=delay.astype(jnp.int32),
                        sent=jnp.broadcast_to(ctrl0, (d + 1, ctrl0.shape[0])), k=jnp.int32(0))


MODEL_FIELDS = ("body_mass", "body_inertia", "body_ipos", "geom_friction", "actuator_gainprm", "actuator_biasprm",
                "dof_damping", "dof_armature")
"""The model fields a ``Perturbation`` replaces."""


def narrowed(scene: Scene, p: Perturbation, width) -> Perturbation:
    """``p`` (one fall's) with every perturbed field moved back toward the MJCF's by the factor ``width`` in [0, 1]
    (1: ``p``, 0: the MJCF's fields), the delay likewise (rounded to whole steps): the draw of a narrower range,
    for a curriculum (``rl.config.CurriculumConfig.dynamics_start``)."""
    m = scene.mj_model
    w = jnp.asarray(width, jnp.float32)
    fields = {f: jnp.asarray(getattr(m, f), jnp.float32) + w * (getattr(p, f) - jnp.asarray(getattr(m, f), jnp.float32))
              for f in MODEL_FIELDS}
    delay = jnp.round(w * p.delay).astype(jnp.int32)
    return p.replace(**fields, mass=fields["body_mass"].sum(), delay=delay)


def apply(m: mjx.Model, p: Perturbation) -> mjx.Model:
    """The model ``m`` with the fall's perturbed fields."""
    return m.replace(**{f: getattr(p, f) for f in MODEL_FIELDS})


def send(p: Perturbation, targets) -> tuple[jax.Array, Perturbation]:
    """Send ``targets`` (nu,) this step: (the targets the actuators receive now, the perturbation with them in its
    ring): those sent ``p.delay`` steps ago."""
    n = p.sent.shape[0]
    sent = p.sent.at[p.k % n].set(targets)
    return sent[(p.k - p.delay) % n], p.replace(sent=sent, k=p.k + 1)


def cpu_model(scene: Scene, p: Perturbation) -> mujoco.MjModel:
    """A copy of the scene's MuJoCo model with one fall's perturbed fields (``p`` of one fall): CPU MuJoCo's twin
    of that fall's robot (``reference.cpu_fall``)."""
    m = copy.copy(scene.mj_model)
    for f in MODEL_FIELDS:
        getattr(m, f)[:] = np.asarray(getattr(p, f), np.float64)
    return m
