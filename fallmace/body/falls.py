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

from fallmace.body import events, ik, rollout
from fallmace.body.controllers import DPInputs, PolicyInputs, dp_control, policy_control, triangle_state
from fallmace.body.projection import project
from fallmace.body.scene import Scene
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
    """The torso's largest pitch (rad, unwrapped; ``rollout.torso_pitch``): past pi the fall went over the head."""
    log: events.ContactLog | None = None
    """The measured contacts (``events.ContactLog``)."""
    prediction: events.Prediction | None = None
    """What the abstract model predicted for them (a planning controller's; None for Unplanned)."""

    @property
    def tumbled(self):
        """The fall went over the robot's head (``rollout.tumbled``)."""
        return np.asarray(rollout.tumbled(self.max_torso_pitch))


def fall_summary(sim: rollout.FallSim, ctrl_state=None) -> FallSummary:
    """The figures of (a batch of) finished full-body falls, with the controller's predictions if it kept any."""
    return FallSummary(max_window_impulse=sim.meter.max_window, part_window_impulse=sim.meter.max_part_window,
                       first_touch=sim.first_touch, touching0=sim.touching0, peak_accel_g=sim.peak_accel_g,
                       max_torso_pitch=sim.max_pitch, log=sim.log, prediction=getattr(ctrl_state, "pred", None))


@functools.partial(jax.jit, static_argnums=(0, 3))
def push_phase(scene: Scene, stance, push, push_s: float = 0.1):
    """(B,) scenarios -> (sims after the push, their measured abstract states): the pose held while pushed."""
    n = int(round(push_s / scene.dt))

    def one(st, f):
        sim = rollout.reset(scene, st, f, push_s)
        sim, _, _ = rollout.simulate(scene, rollout.unplanned, sim, jnp.asarray(scene.stance_ctrl)[st], n)
        return sim, project(scene, sim.data, sim.contact)

    return jax.vmap(one)(stance, push)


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


def unplanned_falls(scene: Scene, sims, stance, **kw):
    return continue_falls(scene, rollout.unplanned, sims, jnp.asarray(scene.stance_ctrl)[jnp.asarray(stance)], **kw)


def dp_falls(scene: Scene, kin: ik.Kinematics, planner, sims, s0: FallState, stance, **kw):
    """DP: plans from the measured initial states, executed open loop through the joint-level policy."""
    from fallmace.body.controllers import dp_targets

    s0 = jax.tree.map(np.asarray, s0)
    plans = planner.falls(s0, planner.depth + 1)
    c1, c2, target = dp_targets(planner.model, plans)
    base = jnp.asarray(scene.stance_qpos)[jnp.asarray(stance)]
    cs = jax.vmap(lambda b, a, c, t: triangle_state(kin, b, a, c, t))(base, c1, c2, target)
    summary, tr = continue_falls(scene, dp_control, sims, cs, inputs=DPInputs(kin=kin), **kw)
    return (summary.replace(prediction=events.plan_prediction(plans)), tr), plans


def policy_falls(scene: Scene, kin: ik.Kinematics, net, model, params, sims, stance, **kw):
    """The policy: queried from the projected state after the push and at every new contact."""
    base = jnp.asarray(scene.stance_qpos)[jnp.asarray(stance)]
    cs = jax.vmap(lambda b: triangle_state(kin, b, jnp.zeros(1, jnp.int32), -jnp.ones(1, jnp.int32), jnp.zeros((1, 3))))(base)
    inputs = PolicyInputs(net=net, model=model, params=params, kin=kin)
    return continue_falls(scene, policy_control, sims, cs, inputs=inputs, **kw)
