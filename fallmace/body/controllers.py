"""The three full-body controllers behind one interface (``rollout.Controller``): Unplanned, DP, the MACE policy.

All three track position targets through the robot's position actuators.
Unplanned holds the initial pose. DP and the policy use the joint-level policy
of DESIGN section 5: the abstract action of the next contact gives the
stopper triangle at impact, (r1, r2, theta2), and one damped-least-squares IK
step per control step moves the pose toward it (``ik.ik_step``; the PD servos
track the iterate). DP executes its plan from the initial abstract state open
loop (2015), advancing one planned contact at each new floor contact; the
policy is queried again at every new contact from the projected robot state
(closed loop).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace import mace
from fallmace.abstract import Action, FallModel, FallState, free_phase, stopper_geometry
from fallmace.body import ik
from fallmace.body.projection import project
from fallmace.body.rollout import FallSim
from fallmace.body.scene import Scene


def impact_triple(model: FallModel, state: FallState, action: Action) -> jax.Array:
    """(..., 3) the triangle (r1, r2, theta2) at the stopper's impact that ``action`` plans from ``state``."""
    end, _, _, _ = free_phase(model, state, action.delta, action.rdot)
    r2, _, _, _, _ = stopper_geometry(end.theta1, end.r1, action.theta2)
    return jnp.stack([end.r1, r2, action.theta2], -1)


@struct.dataclass
class TriangleState:
    """A triangle controller's state (one fall)."""

    z: jax.Array
    """(G,) the current IK pose (joint-group values)."""
    base_qpos: jax.Array
    """(nq,) the stance pose that holds the joints outside the groups."""
    c1: jax.Array
    """(K,) pivot of each planned contact."""
    c2: jax.Array
    """(K,) stopper of each planned contact; -1: hold the pose."""
    target: jax.Array
    """(K, 3) target triangle of each planned contact."""
    k: jax.Array
    """Index of the contact being prepared."""
    fresh: jax.Array
    """The policy must be queried at this step (the first step, or a new contact)."""


def triangle_state(kin: ik.Kinematics, base_qpos, c1, c2, target) -> TriangleState:
    base_qpos = jnp.asarray(base_qpos, jnp.float32)
    return TriangleState(z=ik.group_values(kin, base_qpos), base_qpos=base_qpos, c1=jnp.asarray(c1, jnp.int32),
                         c2=jnp.asarray(c2, jnp.int32), target=jnp.asarray(target, jnp.float32), k=jnp.int32(0),
                         fresh=jnp.bool_(True))


def _track(scene: Scene, kin: ik.Kinematics, cs: TriangleState) -> tuple[jax.Array, TriangleState]:
    k = jnp.minimum(cs.k, cs.c2.shape[0] - 1)
    c2 = cs.c2[k]
    z_ref = ik.group_values(kin, cs.base_qpos)
    z_new, _ = ik.ik_step(scene, kin, cs.base_qpos, cs.z, cs.c1[k], jnp.maximum(c2, 0), cs.target[k], z_ref)
    z = jnp.where((c2 >= 0) & (cs.k < cs.c2.shape[0]), z_new, cs.z)
    return ik.actuator_targets(kin, cs.base_qpos, z), cs.replace(z=z)


def make_dp_controller(kin: ik.Kinematics):
    """DP: the planned contacts in order; the next one at each new floor contact."""

    def control(scene: Scene, sim: FallSim, cs: TriangleState):
        cs = cs.replace(k=cs.k + sim.new_contact.astype(jnp.int32))
        return _track(scene, kin, cs)

    return control


def dp_targets(model: FallModel, plans) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per fall the planned contacts' (c1 (B, K), c2 (B, K), target triangles (B, K, 3)) from replayed DP plans
    (``evaluation.MethodFalls``: the states before each contact come from its replay)."""
    fall = plans.fall
    before = jax.tree.map(lambda x: jnp.asarray(x[:-1]), fall.states)  # (K, B) the state before each contact
    tri = impact_triple(model, before, Action.from_array(jnp.swapaxes(jnp.asarray(plans.actions), 0, 1)))
    c2 = np.where(np.asarray(fall.taken & fall.feasible).T, plans.parts, -1)
    return np.asarray(before.c1).T, c2, np.swapaxes(np.asarray(tri), 0, 1)


def policy_triangle(scene: Scene, net: mace.MACE, model: FallModel, params, d, contact):
    """The policy's query from a robot state pivoting on ``contact``: (abstract state, next part (-1: none), triangle (3,))."""
    s = project(scene, d, contact)
    part, action, _ = mace.act(net, model, params, jax.tree.map(lambda x: x[None], s))
    return s, part[0], impact_triple(model, s, jax.tree.map(lambda x: x[0], action))


def make_policy_controller(kin: ik.Kinematics, net: mace.MACE, model: FallModel, params):
    """The MACE policy, queried from the projected state at the start and at every new floor contact."""

    def control(scene: Scene, sim: FallSim, cs: TriangleState):
        query = cs.fresh | sim.new_contact
        s, c2, tri = policy_triangle(scene, net, model, params, sim.data, sim.contact)
        cs = cs.replace(c1=jnp.where(query, s.c1[None], cs.c1), c2=jnp.where(query, c2[None], cs.c2),
                        target=jnp.where(query, tri[None], cs.target), fresh=jnp.bool_(False))
        return _track(scene, kin, cs)

    return control
