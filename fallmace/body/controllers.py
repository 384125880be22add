"""The three full-body controllers behind one interface (``rollout.Controller``): Unplanned, DP, the MACE policy.

All three track position targets through the robot's position actuators.
Unplanned holds the initial pose. DP and the policy use the joint-level policy
of Kumar, Ha & Liu 2017 (docs/body.md): the abstract action of the next contact gives the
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

from fallmace.body import events, ik
from fallmace.body.projection import project
from fallmace.body.rollout import FallSim
from fallmace.body.scene import Scene
from fallmace.infra.batching import where_needed
from fallmace.learning import mace
from fallmace.model.abstract import Action, FallModel, FallState, free_phase, phase, stopper_geometry


def is_falling(state: FallState, gravity) -> jax.Array:
    """The pendulum topples forward: moving forward and past the vertical, or with the energy to pass it
    (``dtheta1 > sqrt(2 g (1 - cos theta1) / r1)``, docs/model.md). ``gravity`` is the abstract model's g (m/s^2),
    the same g that the projected state is judged by everywhere else."""
    energy = 0.5 * state.dtheta1**2 > gravity * (1.0 - jnp.cos(state.theta1)) / state.r1
    return (state.dtheta1 > 0) & ((state.theta1 >= 0) | energy)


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
    """The policy is still to be queried for the first time (it is, once the robot falls)."""
    final: jax.Array
    """The abstract model ends the fall at the prepared contact: at the next contact the pose is held."""
    key: jax.Array
    """PRNG key of an exploring policy's draws."""
    pred: events.Prediction
    """What the abstract model predicted for each contact the policy prepared (``events.Prediction``)."""


def triangle_state(kin: ik.Kinematics, base_qpos, c1, c2, target, key=None) -> TriangleState:
    base_qpos = jnp.asarray(base_qpos, jnp.float32)
    key = jax.random.PRNGKey(0) if key is None else key
    return TriangleState(z=ik.group_values(kin, base_qpos), base_qpos=base_qpos, c1=jnp.asarray(c1, jnp.int32),
                         c2=jnp.asarray(c2, jnp.int32), target=jnp.asarray(target, jnp.float32), k=jnp.int32(0),
                         fresh=jnp.bool_(True), final=jnp.bool_(False), key=key, pred=events.prediction_init())


SETTLE = ("hold", "stance", "legs", "arms")
"""What the pose does when no contact is being prepared (after the plan, or where the abstract model ended the
fall): hold the last IK pose, return to the pose the fall started from, return the legs to it and hold the arms,
or return the arms to it and hold the legs."""


def _track(scene: Scene, kin: ik.Kinematics, cs: TriangleState, settle: str = "stance") -> tuple[jax.Array, TriangleState]:
    k = jnp.minimum(cs.k, cs.c2.shape[0] - 1)
    c2 = cs.c2[k]
    z_ref = ik.group_values(kin, cs.base_qpos)
    z_new, _ = ik.ik_step(scene, kin, cs.base_qpos, cs.z, cs.c1[k], jnp.maximum(c2, 0), cs.target[k],
                          ik.reference(kin, cs.base_qpos, c2))
    arms = jnp.asarray(kin.moves_hands)
    idle = {"hold": cs.z, "stance": z_ref, "legs": jnp.where(arms, cs.z, z_ref), "arms": jnp.where(arms, z_ref, cs.z)}[settle]
    z = jnp.where((c2 >= 0) & (cs.k < cs.c2.shape[0]), z_new, idle)
    return ik.actuator_targets(kin, cs.base_qpos, z), cs.replace(z=z)


@struct.dataclass
class DPInputs:
    """What the DP controller reads besides its state: the IK's kinematics (static)."""

    kin: ik.Kinematics = struct.field(pytree_node=False)
    settle: str = struct.field(pytree_node=False, default="stance")
    """After the plan: ``SETTLE``."""


def dp_control(scene: Scene, sim: FallSim, cs: TriangleState, inputs: DPInputs):
    """DP: the planned contacts in order; the next one at each new floor contact."""
    cs = cs.replace(k=cs.k + sim.new_contact.astype(jnp.int32))
    return _track(scene, inputs.kin, cs, inputs.settle)


def dp_targets(model: FallModel, plans) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per fall the planned contacts' (c1 (B, K), c2 (B, K), target triangles (B, K, 3)) from replayed DP plans
    (``fall.PlannedFalls``, time-major: the states before each contact come from its replay). Batch-major out: each
    fall's controller state holds its own plan."""
    fall = plans.fall
    before = jax.tree.map(lambda x: jnp.asarray(x[:-1]), fall.states)  # (K, B) the state before each contact
    tri = impact_triple(model, before, Action.from_array(jnp.asarray(plans.actions)))
    c2 = np.where(np.asarray(fall.taken & fall.feasible), plans.parts, -1)
    return np.asarray(before.c1).T, c2.T, np.swapaxes(np.asarray(tri), 0, 1)


@struct.dataclass
class Query:
    """The policy's answer from one robot state, and what the abstract model predicts of it."""

    state: FallState
    """The projected abstract state it was asked from."""
    part: jax.Array
    """Next body part (-1: c1 has no successor)."""
    action: jax.Array
    """(3,) the action (theta2, delta, rdot)."""
    triangle: jax.Array
    """(3,) the stopper triangle (r1, r2, theta2) at the planned impact."""
    final: jax.Array
    """The abstract model ends the fall at that contact (or no stopper was chosen)."""
    after: FallState
    """The phase's predicted state after the impact."""
    transition: object
    """The phase's ``abstract.Transition``."""


def policy_query(net: mace.MACE, model: FallModel, params, s: FallState, key=None, temperature=None, noise: float = 0.0,
                 rescue: bool = False) -> Query:
    """The policy's query from the projected abstract state ``s``: greedy, or with ``key`` exploring (Boltzmann
    expert choice at ``temperature``, Gaussian action noise of ``noise`` x the range; ``mace.act``)."""
    part, action, _ = mace.act(net, model, params, jax.tree.map(lambda x: x[None], s), key, temperature, noise, rescue)
    part, action = part[0], jax.tree.map(lambda x: x[0], action)
    nxt, tr = phase(model, s, jnp.maximum(part, 0), action)
    return Query(state=s, part=part, action=action.as_array(), triangle=impact_triple(model, s, action),
                 final=tr.done | (part < 0), after=nxt, transition=tr)


def policy_triangle(scene: Scene, net: mace.MACE, model: FallModel, params, d, contact, key=None, temperature=None,
                    noise: float = 0.0, rescue: bool = False) -> Query:
    """The policy's query from a robot state pivoting on ``contact`` (``policy_query`` of its projection)."""
    return policy_query(net, model, params, project(scene, d, contact), key, temperature, noise, rescue)


@struct.dataclass
class PolicyInputs:
    """What the policy controller reads besides its state: the weights and the abstract model are traced inputs, so
    another policy of the same shape (each seed, each checkpoint) reuses the compiled MJX rollout."""

    net: mace.MACE
    model: FallModel
    params: dict
    kin: ik.Kinematics = struct.field(pytree_node=False)
    temperature: jax.Array | None = None
    """Boltzmann temperature of the expert choice when exploring (``noise`` > 0 or a temperature given)."""
    noise: float = struct.field(pytree_node=False, default=0.0)
    """Exploration noise on the chosen action (fraction of its range); exploring draws from the controller
    state's key."""
    settle: str = struct.field(pytree_node=False, default="stance")
    """Where the abstract model ended the fall: ``SETTLE``."""
    rescue: bool = struct.field(pytree_node=False, default=False)
    """The fallback's rescue search (``mace._rescue``) at the greedy queries (off by default, as the rollouts that
    made the project's figures ran it)."""
    last_parts: tuple[int, ...] = struct.field(pytree_node=False, default=())
    """Body parts after whose landing no further contact is prepared (the fall is taken as over and the pose
    settles), whatever the abstract model plans beyond them."""

    query_slots: int = struct.field(pytree_node=False, default=16)
    """Falls of a batch queried together (``infra.batching.where_needed``): at each physics step the policy runs on
    the falls that need a query only, this many at a time."""

    @property
    def explores(self) -> bool:
        return self.temperature is not None


def policy_control(scene: Scene, sim: FallSim, cs: TriangleState, inputs: PolicyInputs):
    """The MACE policy, closed loop: queried from the projected state once the robot falls (``is_falling``; until
    then the stance is held) and again at every new floor contact, unless the abstract model ended the fall at
    the contact just made (its transition is ``done``: the fall stops there), after which the pose is held.
    With ``inputs.temperature`` set it explores (a fresh draw per contact from the state's key)."""
    key = jax.random.fold_in(cs.key, sim.log.n) if inputs.explores else None
    s = project(scene, sim.data, sim.contact)
    first = cs.fresh & is_falling(s, inputs.model.gravity)
    query = first | (sim.new_contact & ~cs.fresh & ~cs.final)

    def ask(s, key, model, params, temperature):
        return policy_query(inputs.net, model, params, s, key, temperature, inputs.noise, inputs.rescue)

    # Only the falls that query pay for it (the traced inputs passed, not closed over: ``where_needed``).
    q = where_needed(query, ask, s, key, inputs.model, inputs.params, inputs.temperature, slots=inputs.query_slots)
    # The query prepares the fall's next contact, the log's next slot.
    pred = events.predict(cs.pred, query & (q.part >= 0), sim.log.n, q.part, q.after, q.transition, s, q.action)
    hold = sim.new_contact & ~cs.fresh & cs.final
    c2 = jnp.where(hold, -1, jnp.where(query, q.part, cs.c2[0]))
    cs = cs.replace(c1=jnp.where(query, s.c1[None], cs.c1), c2=c2[None],
                    target=jnp.where(query, q.triangle[None], cs.target), fresh=cs.fresh & ~first,
                    final=jnp.where(query, q.final | jnp.isin(q.part, jnp.asarray(inputs.last_parts, jnp.int32)), cs.final),
                    pred=pred)
    return _track(scene, inputs.kin, cs, inputs.settle)
