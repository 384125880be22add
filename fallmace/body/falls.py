"""Batched scenarios of pushed full-body falls: the push phase, the measured initial abstract state, each controller.

A scenario is (stance, push force). Every controller sees the same push phase
(the initial pose tracked while the push acts); at its end the robot state is
projected to the abstract initial state, from which DP plans and the policy
first acts. ``run`` then continues each fall under a controller. The batch
axis is vmapped and the whole phase is one jitted call.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from fallmace.body import dynamics, events, ik, rollout
from fallmace.body.controllers import DPInputs, PolicyInputs, dp_control, policy_control, triangle_state
from fallmace.body.projection import project
from fallmace.body.scene import Scene
from fallmace.config import DynamicsConfig, RandomFallsConfig
from fallmace.model.abstract import FallState

DURATION_S = 1.5  # a fall is over well before this (first impacts at 0.15-0.5 s)


@struct.dataclass
class FallSummary:
    """Per fall (batched): the impulse figures, the contact order, the head's peak acceleration."""

    max_window_impulse: jax.Array
    """Largest 20 ms window of the whole body's impulse (N s)."""
    part_window_impulse: jax.Array
    """(P + 1,) largest window per body part (N s)."""
    first_touch: jax.Array
    """(P + 1,) time of each part's first floor contact (s; inf if none)."""
    touching0: jax.Array
    peak_accel_g: jax.Array
    max_torso_pitch: jax.Array
    """The torso's largest pitch (rad, unwrapped; ``rollout.torso_pitch``): forward, past pi over the head."""
    max_torso_tilt: jax.Array
    """The torso's largest tilt (rad; ``rollout.FallSim.max_tilt``): past pi the fall tumbled, in any direction."""
    log: events.ContactLog | None = None
    """The measured contacts (``events.ContactLog``)."""
    prediction: events.Prediction | None = None
    """What the abstract model predicted for them (a planning controller's; None for Unplanned)."""

    @property
    def tumbled(self):
        """The fall tumbled: the torso past upside down about any horizontal axis (``rollout.tumbled``)."""
        return np.asarray(rollout.tumbled(self.max_torso_tilt))


def fall_summary(sim: rollout.FallSim, ctrl_state=None) -> FallSummary:
    """The figures of (a batch of) finished full-body falls, with the controller's predictions if it kept any."""
    return FallSummary(max_window_impulse=sim.meter.max_window, part_window_impulse=sim.meter.max_part_window,
                       first_touch=sim.first_touch, touching0=sim.touching0, peak_accel_g=sim.peak_accel_g,
                       max_torso_pitch=sim.max_pitch, max_torso_tilt=sim.max_tilt, log=sim.log,
                       prediction=getattr(ctrl_state, "pred", None))


@struct.dataclass
class Starts:
    """(B,) starts of pushed falls: the stance, its pose (perturbed or not) and the push."""

    stance: jax.Array
    """(B,) int stance index."""
    push: jax.Array
    """(B,) push force (N) along the robot's forward axis."""
    push_s: jax.Array
    """(B,) push duration (s)."""
    push_offset: jax.Array
    """(B, 3) the push point's offset from the push site (m, world)."""
    push_angle: jax.Array
    """(B,) the push's direction from the robot's forward axis, turning left (rad; 0 forward)."""
    qpos: jax.Array
    """(B, nq) the pose at rest before the push."""
    ctrl: jax.Array
    """(B, nu) the actuators' targets that hold it."""
    dyn: dynamics.Perturbation | None = None
    """(B,) each fall's perturbed dynamics (``body.dynamics``); None: the MJCF's."""


def starts(scene: Scene, stance, push, push_s: float = 0.1) -> Starts:
    """The plain starts: the stances' keyframes, pushed at the push site for ``push_s`` s (numpy)."""
    return jax.tree.map(np.asarray, starts_from(scene, stance, push, push_s))


@functools.partial(jax.jit, static_argnums=(0, 2))
def push_starts(scene: Scene, start: Starts, hold_s: float):
    """(B,) starts -> (sims after ``hold_s`` s, their measured abstract states): each start's pose is held while it is
    pushed for its own duration (at most ``hold_s``) and until ``hold_s``."""

    scene.check_batch(start.stance.shape[0])

    def one(s: Starts):
        sim = pushed_sim(scene, s, hold_s)
        return sim, project(scene, sim.data, sim.contact)

    return jax.vmap(one)(start)


def pushed_sim(scene: Scene, s: Starts, hold_s: float) -> rollout.FallSim:
    """One start (unbatched) after ``hold_s`` s of its push phase: its pose held while pushed for its own duration."""
    sim = rollout.reset(scene, s.stance, s.push, s.push_s, s.qpos, s.ctrl, s.push_offset, s.push_angle, s.dyn)
    sim, _, _ = rollout.simulate(scene, rollout.unplanned, sim, s.ctrl, int(round(hold_s / scene.dt)))
    return sim


def push_phase(scene: Scene, stance, push, push_s: float = 0.1):
    """(B,) scenarios -> (sims after the push, their measured abstract states): the stance's pose held while pushed."""
    return push_starts(scene, starts_from(scene, stance, push, push_s), push_s)


def starts_from(scene: Scene, stance, push, push_s: float) -> Starts:
    """The plain starts as JAX arrays: works on traced or sharded (stance, push), keeping their placement."""
    stance = jnp.asarray(stance, jnp.int32)
    b = stance.shape[0]
    f = jnp.float32
    return Starts(stance=stance, push=jnp.asarray(push, f), push_s=jnp.full(b, push_s, f), push_offset=jnp.zeros((b, 3)),
                  push_angle=jnp.zeros(b), qpos=jnp.asarray(scene.stance_qpos, f)[stance],
                  ctrl=jnp.asarray(scene.stance_ctrl, f)[stance])


@functools.partial(jax.jit, static_argnums=(0, 1, 4, 5))
def _continue(scene, controller, sims, ctrl_states, n_steps: int, trace: bool, inputs):
    run = lambda s, c: rollout.simulate(scene, controller, s, c, n_steps, trace, inputs)  # noqa: E731
    return jax.vmap(run)(sims, ctrl_states)


@functools.partial(jax.jit, static_argnums=(0, 1, 4))
def max_window_impulses(scene, controller, sims, ctrl_states, n_steps: int, inputs=None):
    """(B,) max impulse after ``n_steps`` steps of ``controller``: only that figure comes back (benchmarks)."""
    run = lambda s, c: rollout.simulate(scene, controller, s, c, n_steps, inputs=inputs)[0].meter.max_window  # noqa: E731
    return jax.vmap(run)(sims, ctrl_states)


def continue_falls(scene: Scene, controller, sims, ctrl_states, duration_s: float = DURATION_S, trace: bool = False,
                   inputs=None):
    """Run the pushed falls on under ``controller`` (reading ``inputs``) until ``duration_s`` after the start:
    (summaries, traces)."""
    pushed = float(np.asarray(sims.data.time).max())
    n = max(1, int(round((duration_s - pushed) / scene.dt)))
    sims, cs, tr = _continue(scene, controller, sims, ctrl_states, n, trace, inputs)
    return fall_summary(sims, cs), tr


def unplanned_falls(scene: Scene, sims, **kw):
    """Unplanned: the starting pose held."""
    return continue_falls(scene, rollout.unplanned, sims, sims.ctrl0, **kw)


def dp_falls(scene: Scene, kin: ik.Kinematics, planner, sims, s0: FallState, settle: str = "stance",
             last_parts: tuple[int, ...] = (), **kw):
    """DP: plans from the measured initial states, executed open loop through the joint-level policy."""
    from fallmace.body.controllers import dp_targets

    s0 = jax.tree.map(np.asarray, s0)
    plans = planner.falls(s0, planner.depth + 1)
    c1, c2, target = dp_targets(planner.model, plans)
    if last_parts:  # nothing planned after the first of ``last_parts`` lands
        after = np.cumsum(np.isin(c2, last_parts), 1) - np.isin(c2, last_parts) > 0
        c2 = np.where(after, -1, c2)
    cs = jax.vmap(lambda b, a, c, t: triangle_state(kin, b, a, c, t))(sims.qpos0, c1, c2, target)
    summary, tr = continue_falls(scene, dp_control, sims, cs, inputs=DPInputs(kin=kin, settle=settle), **kw)
    return (summary.replace(prediction=events.plan_prediction(plans)), tr), plans


def policy_falls(scene: Scene, kin: ik.Kinematics, net, model, params, sims, settle: str = "stance",
                 last_parts: tuple[int, ...] = (), **kw):
    """The policy: queried from the projected state after the push and at every new contact."""
    cs = jax.vmap(lambda b: triangle_state(kin, b, jnp.zeros(1, jnp.int32), -jnp.ones(1, jnp.int32), jnp.zeros((1, 3))))(
        sims.qpos0)
    inputs = PolicyInputs(net=net, model=model, params=params, kin=kin, settle=settle, last_parts=tuple(last_parts))
    return continue_falls(scene, policy_control, sims, cs, inputs=inputs, **kw)


@functools.partial(jax.jit, static_argnums=(0, 2, 3, 4, 5))
def random_starts(scene: Scene, key, n: int, cfg: RandomFallsConfig, stance_only: int | None = None,
                  dyn: DynamicsConfig | None = None) -> Starts:
    """``n`` randomised starts (jittable): a uniform stance (or all of stance ``stance_only``), push force and
    duration, a Gaussian push point offset, and the stance's joint angles perturbed (the actuated joints, within
    their limits; the actuators hold the perturbed pose), the robot re-seated so that its pivot's sites keep the
    keyframe's height; with ``dyn`` active, each fall's dynamics perturbed (``body.dynamics``; its own key, so the
    other draws are those of the unperturbed set)."""
    m = scene.mj_model
    adr = np.asarray(m.jnt_qposadr[m.actuator_trnid[:, 0]])
    lo, hi = np.asarray(m.jnt_range[m.actuator_trnid[:, 0]]).T
    pivots = np.asarray([st.contact for st in scene.spec.stances])
    sites = np.asarray(scene.part_sites)[pivots]  # (n_stances, S) the pivot's sites per stance
    k = jax.random.split(key, 5)
    stance = jax.random.randint(k[0], (n,), 0, len(scene.spec.stances)).astype(jnp.int32)
    if stance_only is not None:
        stance = jnp.full(n, stance_only, jnp.int32)
    scale = scene.spec.push_scale  # the config's pushes are the BioloidGP's (RandomFallsConfig)
    push = jax.random.uniform(k[1], (n,), minval=cfg.push_min * scale, maxval=cfg.push_max * scale)
    push_s = jax.random.uniform(k[2], (n,), minval=cfg.push_s_min, maxval=cfg.push_s_max)
    offset = cfg.push_offset_m * jax.random.normal(k[3], (n, 3))
    # The direction's own key (folded in): the other draws stay those of forward-only sets.
    angle = jax.random.uniform(jax.random.fold_in(key, 5), (n,), minval=-cfg.push_angle_max, maxval=cfg.push_angle_max)
    base = jnp.asarray(scene.stance_qpos, jnp.float32)[stance]
    joints = jnp.clip(base[:, adr] + cfg.joint_sigma * jax.random.normal(k[4], (n, len(adr))), lo, hi)
    qpos = base.at[:, adr].set(joints)
    ctrl = jnp.asarray(scene.stance_ctrl, jnp.float32)[stance] + (joints - base[:, adr])

    def lowest(q, st):
        d = mjx.kinematics(scene.kin_model, mjx.make_data(scene.kin_model).replace(qpos=q))
        return d.site_xpos[jnp.asarray(sites)[st], 2].min()

    drop = jax.vmap(lowest)(qpos, stance) - jax.vmap(lowest)(base, stance)
    qpos = qpos.at[:, 2].add(-drop)
    perturbed = None
    if dyn is not None and dyn.active:
        keys = jax.random.split(jax.random.fold_in(key, 6), n)
        perturbed = jax.vmap(lambda k, c: dynamics.sample(scene, dyn, k, c))(keys, ctrl)
    return Starts(stance=stance, push=push, push_s=push_s, push_offset=offset, push_angle=angle, qpos=qpos, ctrl=ctrl,
                  dyn=perturbed)
