"""Batched pushed falls of the full robot in MJX: ``reset`` and ``step`` on a ``FallSim`` pytree, ``simulate`` over time.

A fall starts from a stance's keyframe; a push of ``push`` N along the robot's
forward axis acts at the push site on the torso for ``push_s`` seconds; a
controller gives the position targets of the actuators at every step. The sim
records the impulse metric (``contacts``), each body part's first floor contact,
each new contact's figures (``events.ContactLog``), the torso's pitch and the
peak head acceleration.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from fallmace.body import contacts, dynamics, events, physics
from fallmace.body.projection import project
from fallmace.body.scene import Scene, push_direction, push_wrench
from fallmace.sim.metrics import GRAVITY, TOUCH_N  # noqa: F401  (re-exported: the thresholds of every fall)


@struct.dataclass
class FallSim:
    data: mjx.Data
    meter: contacts.ImpulseMeter
    push: jax.Array
    """Push force (N)."""
    push_s: jax.Array
    """Push duration (s)."""
    push_offset: jax.Array
    """(3,) the push point's offset from the push site, in the world (m)."""
    push_dir: jax.Array
    """(3,) the push's direction, a horizontal unit vector in the world (``scene.push_direction``)."""
    touching0: jax.Array
    """(P + 1,) parts on the floor at the start (the stance's support)."""
    first_touch: jax.Array
    """(P + 1,) time of each part's first floor contact after the start (s; inf if none)."""
    contact: jax.Array
    """Index of the current contact body part: the stance's pivot, then the last part to land."""
    new_contact: jax.Array
    """A part landed in this step."""
    peak_accel_g: jax.Array
    """Peak magnitude of the head accelerometer (G; 1 at rest)."""
    forces: jax.Array
    """(P + 1,) vertical floor force per part after the last step (N)."""
    pitch: jax.Array
    """The torso's pitch (rad): its up axis from the vertical in the sagittal plane, forward positive, unwrapped
    (0 standing, pi/2 lying face down, pi upside down, past pi over its head)."""
    max_pitch: jax.Array
    """The largest pitch so far (rad)."""
    tilt: jax.Array
    """(2,) the torso's tilt vector in the horizontal frame (forward, left): its up axis's angle from the vertical
    (rad) along the direction it leans, unwrapped through upside down (``tilt_step``): its length passes pi when the
    torso rotates past upside down about any horizontal axis, forward, backward or sideways."""
    max_tilt: jax.Array
    """The largest tilt angle so far (rad; the tilt vector's length): past pi the fall tumbled."""
    log: events.ContactLog
    """Each new contact's part, time, impulse and projected states (``events.ContactLog``)."""
    qpos0: jax.Array
    """(nq,) the pose the fall started from (the controllers hold its joints outside their groups)."""
    ctrl0: jax.Array
    """(nu,) the actuator targets that held it (Unplanned keeps them)."""
    dyn: dynamics.Perturbation | None = None
    """The fall's perturbed dynamics (``body.dynamics``); None: the scene's model as it is."""

    def model(self, scene: Scene) -> mjx.Model:
        """The model this fall is simulated on."""
        return scene.mjx_model if self.dyn is None else dynamics.apply(scene.mjx_model, self.dyn)

    def mass(self, scene: Scene):
        """The robot's mass (kg) in this fall."""
        return scene.mass if self.dyn is None else self.dyn.mass


def torso_pitch(scene: Scene, d: mjx.Data) -> jax.Array:
    """The torso's pitch in (-pi, pi]: the angle of its up axis from the vertical, forward positive (rad)."""
    up_axis = d.xmat[scene.torso_body][:, 2]  # the torso's local z (its up at the stance) in the world
    return jnp.arctan2(up_axis @ jnp.asarray(scene.forward, jnp.float32), up_axis @ jnp.asarray(scene.up, jnp.float32))


def unwrap_step(previous, raw):
    """The unwrapped angle after ``previous`` (unwrapped) when the wrapped angle is now ``raw``: a step of less than
    pi per physics step, so the turn count is exact."""
    return previous + jnp.mod(raw - previous + jnp.pi, 2 * jnp.pi) - jnp.pi


TUMBLE_PITCH = math.pi
"""A fall tumbled when the torso turned past this: upside down, past the vertical (``tumbled``)."""


def tilt_step(scene: Scene, d: mjx.Data, previous) -> jax.Array:
    """(2,) the torso's tilt vector after the step (``FallSim.tilt``), from the last one ``previous`` (2,).

    The torso's up axis u lies at angle a = atan2(|u_h|, u . up) in [0, pi] from the vertical, leaning along the
    unit horizontal direction e = u_h / |u_h| (u_h: u in the frame (forward, left)). The same orientation of the axis
    is a e and (a - 2 pi) e; the one nearer the last tilt is kept, so a torso that turns through upside down goes on
    to a tilt longer than pi (in a forward fall the tilt is (pitch, 0) with the unwrapped pitch). Upright (u_h = 0)
    the direction is the last one's."""
    u = d.xmat[scene.torso_body][:, 2]
    f = jnp.asarray(scene.forward, jnp.float32)
    up = jnp.asarray(scene.up, jnp.float32)
    h = jnp.stack([u @ f, u @ jnp.cross(up, f)])
    norm = jnp.linalg.norm(h)
    a = jnp.arctan2(norm, u @ up)
    last = jnp.linalg.norm(previous)
    e = jnp.where(norm > 1e-6, h / jnp.maximum(norm, 1e-12),
                  jnp.where(last > 1e-6, previous / jnp.maximum(last, 1e-12), jnp.asarray([1.0, 0.0])))
    near, far = a * e, (a - 2 * jnp.pi) * e
    pick = jnp.linalg.norm(near - previous) <= jnp.linalg.norm(far - previous)
    return jnp.where(pick, near, far)


def tumbled(max_tilt) -> jax.Array:
    """Whether a fall tumbled: its torso turned past upside down about any horizontal axis (``FallSim.max_tilt``
    past ``TUMBLE_PITCH``): over the head, backward over the back, or rolled over sideways."""
    return jnp.asarray(max_tilt) > TUMBLE_PITCH


def reset(scene: Scene, stance, push, push_s=0.1, qpos=None, ctrl=None, push_offset=None, push_angle=0.0,
          dyn: dynamics.Perturbation | None = None) -> FallSim:
    """A fall at rest in stance ``stance`` (index into the robot's stances), about to be pushed with ``push`` N for
    ``push_s`` s; ``qpos``/``ctrl`` replace the stance's keyframe (a perturbed stance), ``push_offset`` (3,) moves the
    push point (m, world), ``push_angle`` turns the push from the forward axis to the left (rad); ``dyn`` perturbs
    the robot's dynamics (``body.dynamics``)."""
    m = scene.mjx_model if dyn is None else dynamics.apply(scene.mjx_model, dyn)
    d = scene.make_data()
    qpos = jnp.asarray(scene.stance_qpos)[stance] if qpos is None else qpos
    ctrl = jnp.asarray(scene.stance_ctrl)[stance] if ctrl is None else ctrl
    d = d.replace(qpos=jnp.asarray(qpos, jnp.float32), ctrl=jnp.asarray(ctrl, jnp.float32))
    d = mjx.forward(m, d)
    forces = contacts.part_forces(scene, d)
    p = scene.n_parts
    pivot = jnp.asarray([s.contact for s in scene.spec.stances], jnp.int32)[stance]
    pitch = torso_pitch(scene, d)
    tilt = tilt_step(scene, d, jnp.zeros(2))
    offset = jnp.zeros(3) if push_offset is None else jnp.asarray(push_offset, jnp.float32)
    return FallSim(data=d, meter=contacts.meter_init(p, scene.dt), push=jnp.float32(push), push_s=jnp.float32(push_s),
                   push_offset=offset, push_dir=push_direction(scene, jnp.float32(push_angle)), touching0=forces > TOUCH_N,
                   first_touch=jnp.full(p + 1, jnp.inf), contact=pivot, new_contact=jnp.bool_(False),
                   peak_accel_g=jnp.float32(0.0), forces=forces, pitch=pitch, max_pitch=pitch, tilt=tilt,
                   max_tilt=jnp.linalg.norm(tilt), log=events.log_init(),
                   qpos0=d.qpos, ctrl0=d.ctrl, dyn=dyn)


def step(scene: Scene, sim: FallSim, targets, log_contacts: bool = True) -> FallSim:
    """One physics step with actuator position targets ``targets`` (nu,); ``log_contacts`` False leaves ``sim.log`` as it is
    (no projection per step: the learning environment, which does not read it)."""
    m, d, dyn = sim.model(scene), sim.data, sim.dyn
    if dyn is not None:  # the actuators get the target sent ``dyn.delay`` steps ago
        targets, dyn = dynamics.send(dyn, targets)
    pushing = d.time < sim.push_s
    xfrc = jnp.where(pushing, push_wrench(scene, d, sim.push, sim.push_offset, sim.push_dir), 0.0)
    d = physics.step(scene.physics, m, d.replace(ctrl=targets, xfrc_applied=xfrc))
    forces = contacts.part_forces(scene, d)
    meter = contacts.meter_update(sim.meter, forces, sim.mass(scene), GRAVITY, scene.dt)
    touch = forces > TOUCH_N
    landed = touch & ~sim.touching0 & jnp.isinf(sim.first_touch)
    landed = landed.at[-1].set(False)  # geoms of no part never become the contact
    first = jnp.where(landed, d.time, sim.first_touch)
    # A landing part that is a successor of the current contact in the contact graph becomes the current
    # contact (the lowest index if two land in one step); other touches (a heel coming down behind the
    # hands) are recorded but do not move the pivot.
    succ = jnp.asarray(scene.spec.successors)[sim.contact]
    stopper = landed[:-1] & succ
    new = stopper.any()
    contact = jnp.where(new, jnp.argmax(stopper), sim.contact).astype(jnp.int32)
    accel = jnp.linalg.norm(d.sensordata[scene.imu_adr: scene.imu_adr + 3]) / GRAVITY
    pitch = unwrap_step(sim.pitch, torso_pitch(scene, d))
    tilt = tilt_step(scene, d, sim.tilt)
    log = sim.log
    if log_contacts:
        log = events.log_update(log, new, contact, d.time, meter.ring.sum(), project(scene, d, contact),
                                contacts.window_steps(scene.dt))
    return sim.replace(data=d, meter=meter, first_touch=first, contact=contact, new_contact=new,
                       peak_accel_g=jnp.maximum(sim.peak_accel_g, accel), forces=forces, pitch=pitch,
                       max_pitch=jnp.maximum(sim.max_pitch, pitch), tilt=tilt,
                       max_tilt=jnp.maximum(sim.max_tilt, jnp.linalg.norm(tilt)), log=log, dyn=dyn)


Controller = Callable[[Scene, FallSim, object, object], tuple[jax.Array, object]]
"""(scene, sim, controller state, inputs) -> (actuator targets (nu,), new controller state).

A controller is a module-level function (stable under jit's static-argument cache); everything it reads that can
change between calls (a policy's weights, the abstract model) comes in ``inputs``, a traced pytree shared by the
batch, so a second policy of the same shape reuses the compiled rollout."""


def simulate(scene: Scene, controller: Controller, sim: FallSim, ctrl_state, n_steps: int, trace: bool = False, inputs=None):
    """Run ``n_steps`` steps of one fall (vmap it for a batch). Returns (sim, ctrl_state, trace or None).

    The trace holds per step the time, the whole-body vertical floor force, the
    per-part forces, the 20 ms window and qpos, for impulse profiles and filmstrips.
    """

    def body(carry, _):
        sim, cs = carry
        targets, cs = controller(scene, sim, cs, inputs)
        sim = step(scene, sim, targets)
        out = None
        if trace:
            f = sim.forces
            out = {"time": sim.data.time, "force": f.sum(), "part_force": f, "window": sim.meter.ring.sum(),
                   "qpos": sim.data.qpos}
        return (sim, cs), out

    (sim, ctrl_state), out = jax.lax.scan(body, (sim, ctrl_state), None, length=n_steps)
    return sim, ctrl_state, out


def unplanned(scene: Scene, sim: FallSim, state, inputs=None):
    """The Unplanned controller: track the initial pose (``state`` holds its targets; no inputs)."""
    return state, state
