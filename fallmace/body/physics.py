"""The simulator under every batched fall: MJX's backend (JAX or Warp) and the physics options (docs/body.md, "Physics").

``PhysicsConfig`` (``fallmace.config``) picks the backend and may override the
MJCF's time step and solver iterations; ``prepare_model`` applies it to a robot's
MuJoCo model. MJX's Warp backend (``mjx.put_model(m, impl="warp")``, the optional
extra ``fallmace[warp]``) keeps the contacts of all worlds of a batch in shared
arrays, so on Warp the floor forces that the impulse meter reads come from one
MuJoCo contact sensor per collision geom against the floor (each contact's force
in its frame, the normal force first, and its normal), which this module adds to
the Warp model; the JAX backend reads its own contact table
(``contacts.part_forces``). ``tests/test_physics.py`` holds both readings to CPU
MuJoCo's ``mj_contactForce``.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fallmace.config import PhysicsConfig
from fallmace.sim.robot import FLOOR_GEOM

SENSOR_PREFIX = "floor_contact_"
SLOT_SIZE = 6
"""Values per contact slot of a floor sensor: the force in the contact frame (3; the normal force first), the normal (3)."""

CONTACTS_PER_PAIR = {
    mujoco.mjtGeom.mjGEOM_SPHERE: 1,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID: 1,
    mujoco.mjtGeom.mjGEOM_CAPSULE: 2,
}
"""MuJoCo's largest number of contacts of a geom of this type against a plane (4 for the other types: box, cylinder,
mesh)."""


def collides_with_floor(model: mujoco.MjModel, geom: int, floor: int) -> bool:
    """Whether geom ``geom`` can touch the floor (their contype/conaffinity bits match; MuJoCo's filter)."""
    if geom == floor:
        return False
    a, b = model.geom_contype, model.geom_conaffinity
    return bool((a[geom] & b[floor]) or (a[floor] & b[geom]))


def prepare_model(mjcf_path: pathlib.Path, physics: PhysicsConfig) -> mujoco.MjModel:
    """The robot's MuJoCo model with ``physics``'s options; for Warp, with a floor contact sensor per collision geom
    (named ``floor_contact_<geom>``; unnamed collision geoms are named ``collision_<k>``)."""
    spec = mujoco.MjSpec.from_file(str(mjcf_path))
    if physics.timestep:
        spec.option.timestep = physics.timestep
    if physics.iterations:
        spec.option.iterations = physics.iterations
    if physics.ls_iterations:
        spec.option.ls_iterations = physics.ls_iterations
    if physics.impl == "warp":
        model = spec.compile()
        floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
        if floor < 0:
            raise ValueError(f"{mjcf_path.name} has no geom named {FLOOR_GEOM!r}")
        geoms = [g for g in range(model.ngeom) if collides_with_floor(model, g, floor)]
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in geoms]
        if not all(names):  # name the unnamed ones on the spec (its geoms compile to the same ids)
            in_order = _geoms_in_compiled_order(spec)
            for i, g in enumerate(geoms):
                if not names[i]:
                    names[i] = in_order[g].name = f"collision_{g}"
        for g, name in zip(geoms, names):
            s = spec.add_sensor(name=SENSOR_PREFIX + name, type=mujoco.mjtSensor.mjSENS_CONTACT,
                                objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=name,
                                reftype=mujoco.mjtObj.mjOBJ_GEOM, refname=FLOOR_GEOM)
            s.intprm[0] = (1 << 1) | (1 << 5)  # data: force, normal
            s.intprm[1] = 0  # reduce: none (every contact in its slot)
            s.intprm[2] = CONTACTS_PER_PAIR.get(mujoco.mjtGeom(model.geom_type[g]), 4)  # slots
        out = spec.compile()
        moved = [n for g, n in zip(geoms, names) if mujoco.mj_name2id(out, mujoco.mjtObj.mjOBJ_GEOM, n) != g]
        if moved:
            raise ValueError(f"{mjcf_path.name}: naming its collision geoms moved {moved}; name them in the MJCF")
        return out
    return spec.compile()


def _geoms_in_compiled_order(spec: mujoco.MjSpec) -> list:
    """The spec's geoms in the order MuJoCo compiles them (depth-first over the bodies, the world's first)."""
    out = []

    def visit(body):
        out.extend(body.geoms)
        for child in body.bodies:
            visit(child)

    visit(spec.worldbody)
    return out


@dataclasses.dataclass(frozen=True)
class FloorSensors:
    """Where each floor contact sensor's slots lie in ``sensordata`` and whose part it reads."""

    adr: np.ndarray
    """(G, K) int: the address of each slot of each sensor (K the most slots of any; a shorter sensor repeats -1)."""
    part: np.ndarray
    """(G,) int: the contact body part of the sensor's geom (P for a geom of no part)."""

    @property
    def contacts_per_world(self) -> int:
        return int((self.adr >= 0).sum())


def floor_sensors(model: mujoco.MjModel, geom_part: np.ndarray) -> FloorSensors:
    """The floor contact sensors ``prepare_model`` added, with their geoms' parts (``geom_part``: (ngeom,))."""
    ids = [i for i in range(model.nsensor) if model.sensor_type[i] == mujoco.mjtSensor.mjSENS_CONTACT
           and (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, i) or "").startswith(SENSOR_PREFIX)]
    slots = max((int(model.sensor_dim[i]) // SLOT_SIZE for i in ids), default=0)
    adr = np.full((len(ids), slots), -1, np.int32)
    for row, i in enumerate(ids):
        n = int(model.sensor_dim[i]) // SLOT_SIZE
        adr[row, :n] = model.sensor_adr[i] + SLOT_SIZE * np.arange(n)
    part = np.asarray([geom_part[model.sensor_objid[i]] for i in ids], np.int32)
    return FloorSensors(adr=adr, part=part)


def constraint_rows_per_world(model: mujoco.MjModel, contacts: int) -> int:
    """Warp's ``njmax``: the constraint rows one world can need (4 pyramid rows per condim-3 contact, a row per limited
    joint, equality and friction-loss rows), rounded up to a multiple of 16."""
    rows = 4 * contacts + int(model.jnt_limited.sum()) + 6 * model.neq + int((model.dof_frictionloss > 0).sum())
    return int(-(-rows // 16) * 16)


def step(physics: PhysicsConfig, m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """One physics step (``mjx.step``), or with ``physics.mujoco_implicit`` on the JAX backend MuJoCo's implicitfast
    step (``implicitfast_step``)."""
    if physics.mujoco_implicit and physics.impl == "jax" and m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
        return implicitfast_step(m, d)
    return mjx.step(m, d)


def implicitfast_step(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """MJX-JAX's ``implicitfast`` step as MuJoCo takes it: the smooth forces' velocity derivative without the
    velocity gain of an actuator whose force sits at its ``forcerange`` (MuJoCo's ``mjd_actuator_vel``: "skip if force
    is clamped"), then MJX's own solve and position update (``mjx._src.forward.implicit``, pinned mujoco-mjx 3.17.0).
    """
    from mujoco.mjx._src import derivative, support
    from mujoco.mjx._src.forward import _advance

    d = mjx.forward(m, d)
    qderiv = derivative.deriv_smooth_vel(m, d)
    affine_bias = m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE
    affine_gain = m.actuator_gaintype == mujoco.mjtGain.mjGAIN_AFFINE
    ctrl = d.ctrl.at[m.actuator_dyntype != mujoco.mjtDyn.mjDYN_NONE].set(d.act)
    vel = m.actuator_biasprm[:, 2] * affine_bias + m.actuator_gainprm[:, 2] * affine_gain * ctrl
    lo, hi = m.actuator_forcerange[:, 0], m.actuator_forcerange[:, 1]
    clamped = m.actuator_forcelimited & ((d.actuator_force <= lo) | (d.actuator_force >= hi))
    moment = d._impl.actuator_moment
    qderiv = qderiv - moment.T @ (moment * jnp.where(clamped, vel, 0.0)[:, None])
    qm = support.full_m(m, d) if support.is_sparse(m) else d._impl.M
    qh, _ = jax.scipy.linalg.cho_factor(qm - m.opt.timestep * qderiv)
    qacc = jax.scipy.linalg.cho_solve((qh, False), d.qfrc_smooth + d.qfrc_constraint)
    return _advance(m, d, d.act_dot, qacc)
