"""The pushed fall as a reinforcement-learning environment in MJX, in the Brax / MuJoCo Playground shape.

``FallEnv.reset(key)`` draws a randomised start (``falls.random_starts``: stance,
push force, duration, point, direction, perturbed joints), holds the stance while
the push acts (the push phase every controller of ``eval.py --full-body`` sees)
and returns a ``State``; ``FallEnv.step(state, action)`` applies joint position
targets for one control period. Both are pure, jittable and vmappable; Brax's
wrappers and PPO (``fallmace.rl.ppo``) take the env as it is (duck-typed: it has
``reset``, ``step``, ``observation_size`` and ``action_size``).

Reward: the decrease of the running maximum of the 20 ms whole-body impulse
(``contacts.ImpulseMeter``, the meter of ``eval.py --full-body``) over the control
period, so that an episode's return telescopes to minus the fall's max impulse
(N s); optional terms subtract the rise of the head's peak acceleration (weighted,
N s per G), a penalty the first time the torso passes upside down (a fall over
the head, ``rollout.tumbled``), the rise of the head part's largest impulse window
(weighted), a penalty the first time the head part touches the floor, the rises of the torso's running maximum
pitch and tilt past their limits
(weighted, N s per rad), all scaled by the curriculum's factor. docs/rl.md gives
the observation's layout.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.body import dynamics, falls, rollout
from fallmace.body.projection import project
from fallmace.body.scene import Scene
from fallmace.rl.config import EnvConfig


@struct.dataclass
class State:
    """One environment's state (Brax's ``envs.State`` fields)."""

    pipeline_state: rollout.FallSim
    obs: jax.Array
    """(observation_size,) what the robot senses (``observe``)."""
    reward: jax.Array
    done: jax.Array
    metrics: dict = struct.field(default_factory=dict)
    info: dict = struct.field(default_factory=dict)


def feet_parts(scene: Scene) -> np.ndarray:
    """The body parts that touch the floor in some stance at rest (the feet): the parts with contact flags
    (CPU MuJoCo on the keyframes, as ``rollout.reset`` judges a touch)."""
    import mujoco

    from fallmace.body.contacts import part_forces_cpu

    m = scene.mj_model
    d = mujoco.MjData(m)
    touching = np.zeros(scene.n_parts, bool)
    for st in range(len(scene.spec.stances)):
        d.qpos[:], d.ctrl[:] = scene.stance_qpos[st], scene.stance_ctrl[st]
        mujoco.mj_forward(m, d)
        touching |= part_forces_cpu(scene, d)[:-1] > rollout.TOUCH_N
    return np.flatnonzero(touching)


def observe(scene: Scene, feet, sim: rollout.FallSim) -> jax.Array:
    """The observation (float32) of a fall's state; layout (docs/rl.md), with nu actuators and P body parts:

    - nu joint angles minus the targets that held the start pose (rad);
    - nu joint velocities (rad/s, x 0.1);
    - 3: gravity's direction in the torso's frame (the IMU's tilt);
    - 3: the torso's angular velocity in its frame (the IMU's gyro, rad/s, x 0.1);
    - 3: the head accelerometer (G);
    - len(feet): floor contact flags of the feet;
    - 1: time since the start (s);
    - P: the current contact part, one-hot; 4: the projected abstract state about it (theta1 rad, dtheta1 rad/s
      x 0.1, r1 m x 5, dr1 m/s), an estimate from the joint angles and the IMU.
    """
    d = sim.data
    act = jnp.asarray(scene.mj_model.actuator_trnid[:, 0])
    q = d.qpos[jnp.asarray(scene.mj_model.jnt_qposadr)[act]]
    dq = d.qvel[jnp.asarray(scene.mj_model.jnt_dofadr)[act]]
    rot = d.xmat[scene.torso_body]
    gravity = rot.T @ jnp.asarray([0.0, 0.0, -1.0])
    free = int(scene.mj_model.jnt_dofadr[scene.mj_model.body_jntadr[scene.torso_body]])
    gyro = d.qvel[free + 3: free + 6]  # the free joint's angular velocity, in the torso's frame
    accel = d.sensordata[scene.imu_adr: scene.imu_adr + 3] / rollout.GRAVITY
    touch = (sim.forces[jnp.asarray(feet)] > rollout.TOUCH_N).astype(jnp.float32)
    s = project(scene, d, sim.contact)
    abstract = jnp.stack([s.theta1, 0.1 * s.dtheta1, 5.0 * s.r1, s.dr1])
    contact = jax.nn.one_hot(sim.contact, scene.n_parts)
    obs = jnp.concatenate([q - sim.ctrl0, 0.1 * dq, gravity, 0.1 * gyro, accel, touch, d.time[None], contact, abstract])
    return jnp.nan_to_num(obs.astype(jnp.float32), nan=0.0, posinf=0.0, neginf=0.0)


def with_sensor_noise(obs, key, sigma: float, nu: int) -> tuple[jax.Array, jax.Array]:
    """``obs`` with Gaussian noise of std ``sigma`` on its sensed entries (the first 2 nu + 9: joint angles and
    velocities, gravity's direction, gyro, accelerometer, in the observation's units), and the key moved on."""
    key, k = jax.random.split(key)
    sensed = 2 * nu + 9
    return obs.at[:sensed].add(sigma * jax.random.normal(k, (sensed,), jnp.float32)), key


def observation_size(scene: Scene, feet) -> int:
    nu = scene.mj_model.nu
    return 2 * nu + 9 + len(feet) + 1 + scene.n_parts + 4


def targets(scene: Scene, sim: rollout.FallSim, action, scale: float) -> jax.Array:
    """(nu,) actuator targets of an action in [-1, 1]^nu: offsets of ``scale`` rad from the start pose's targets,
    clipped to the actuators' control ranges."""
    lo, hi = jnp.asarray(scene.mj_model.actuator_ctrlrange, jnp.float32).T
    return jnp.clip(sim.ctrl0 + scale * jnp.clip(action, -1.0, 1.0), lo, hi)


def settled(sim: rollout.FallSim, speed: float) -> jax.Array:
    """The fall is over: after the push, every joint (and the free joint) slower than ``speed`` (rad/s, m/s)."""
    return (sim.data.time > sim.push_s) & (jnp.abs(sim.data.qvel).max() < speed)


@dataclasses.dataclass(frozen=True, eq=False)
class FallEnv:
    """The fall environment of a robot's scene (static; hashable by identity, as the scene)."""

    scene: Scene
    config: EnvConfig = EnvConfig()
    feet: np.ndarray = dataclasses.field(default=None)

    def __post_init__(self):
        if self.feet is None:
            object.__setattr__(self, "feet", feet_parts(self.scene))

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return max(1, int(round(1.0 / (self.config.control_hz * self.scene.dt))))

    @property
    def episode_steps(self) -> int:
        """Control steps from the push's end to ``duration_s``."""
        hold = self.config.random.push_s_max
        return int(np.ceil((self.config.duration_s - hold) / (self.substeps * self.scene.dt)))

    @property
    def observation_size(self) -> int:
        return observation_size(self.scene, self.feet)

    @property
    def action_size(self) -> int:
        return self.scene.mj_model.nu

    @property
    def backend(self) -> str:
        return "mjx"

    def reset(self, rng, progress=1.0) -> State:
        """A randomised start, pushed with the stance held until the push phase's end (``push_s_max``); ``progress``
        (the curriculum's p in [0, 1], traced) narrows the pushes and the perturbed dynamics and scales the costs as
        ``config.curriculum`` says (1: the full ranges)."""
        cfg = self.config
        start = jax.tree.map(lambda x: x[0], falls.random_starts(self.scene, rng, 1, cfg.random, None, cfg.dynamics))
        start, cost_w, tau = self._curriculum(start, progress)
        sim = falls.pushed_sim(self.scene, start, cfg.random.push_s_max)
        zero = jnp.float32(0.0)
        info = {"max_window": zero, "peak_g": zero, "tumbled": jnp.bool_(False), "head_window": zero,
                "head_touched": jnp.bool_(False),
                "pitch_excess": self._pitch_excess(sim), "tilt_excess": self._tilt_excess(sim), "sent": sim.ctrl0,
                "cost_w": cost_w, "key": jax.random.fold_in(rng, 7)}  # the noise's own key: the starts are those of rng
        if self._filter_ramped:  # the filter's per-step gain at this fall's p (1: targets sent as they are)
            info["alpha"] = jnp.where(tau > 0, 1.0 - jnp.exp(-self.scene.dt / jnp.maximum(tau, 1e-9)), 1.0)
        metrics = {"max_impulse": zero, "head_peak_g": zero, "tumbled": zero}
        obs, info = self._observe(sim, info)
        return State(pipeline_state=sim, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    @property
    def _filter_ramped(self) -> bool:
        """The curriculum widens the target filter's time constant (its gain then travels in the state's info)."""
        cur = self.config.curriculum
        return self.config.filter_tau > 0 and cur.ramp_fraction > 0 and cur.filter_start < 1.0

    def _curriculum(self, start: falls.Starts, progress) -> tuple[falls.Starts, jax.Array, jax.Array]:
        """The start with its push and dynamics narrowed to the curriculum's ranges at ``progress``, the factor on
        the costs' weights and the target filter's time constant (s)."""
        cur = self.config.curriculum
        p = jnp.clip(jnp.asarray(progress, jnp.float32), 0.0, 1.0)
        lerp = lambda a: a + (1.0 - a) * p  # noqa: E731  (a fraction at p = 0, rising to 1 at p = 1)
        lo = self.config.random.push_min * self.scene.spec.push_scale
        start = start.replace(push=lo + lerp(cur.push_start) * (start.push - lo))
        if start.dyn is not None and cur.dynamics_start < 1.0:
            start = start.replace(dyn=dynamics.narrowed(self.scene, start.dyn, lerp(cur.dynamics_start)))
        return start, lerp(cur.cost_start), self.config.filter_tau * lerp(cur.filter_start)

    def _observe(self, sim: rollout.FallSim, info: dict) -> tuple[jax.Array, dict]:
        """The observation, with ``obs_noise`` on its sensed part (the first 2 nu + 9 entries); the info's noise key
        moved on."""
        obs = observe(self.scene, self.feet, sim)
        if self.config.obs_noise <= 0:
            return obs, info
        obs, key = with_sensor_noise(obs, info["key"], self.config.obs_noise, self.action_size)
        return obs, {**info, "key": key}

    def _pitch_excess(self, sim: rollout.FallSim) -> jax.Array:
        """The torso's running maximum pitch past ``pitch_limit`` (rad, >= 0)."""
        return jnp.maximum(sim.max_pitch - self.config.cost.pitch_limit, 0.0).astype(jnp.float32)

    def _tilt_excess(self, sim: rollout.FallSim) -> jax.Array:
        """The torso's running maximum tilt past ``tilt_limit`` (rad, >= 0)."""
        return jnp.maximum(sim.max_tilt - self.config.cost.tilt_limit, 0.0).astype(jnp.float32)

    def step(self, state: State, action) -> State:
        """One control period with the targets of ``action`` (nu,) in [-1, 1]."""
        cfg, sim = self.config, state.pipeline_state
        ctrl = targets(self.scene, sim, action, cfg.action_scale)
        # The servos get the targets low-passed at every physics step (filter_tau > 0), as the deployed controller's
        # filter from the onset (``rl.controller.joint_policy_control``), or the targets themselves.
        alpha = 1.0 - float(np.exp(-self.scene.dt / cfg.filter_tau)) if cfg.filter_tau > 0 else None
        if self._filter_ramped:
            alpha = state.info["alpha"]  # the curriculum's filter at this fall's p

        def physics_step(_, carry):
            s, sent = carry
            sent = ctrl if alpha is None else sent + alpha * (ctrl - sent)
            return rollout.step(self.scene, s, sent, log_contacts=False), sent

        sim, sent = jax.lax.fori_loop(0, self.substeps, physics_step, (sim, state.info["sent"]))
        finite = jnp.all(jnp.isfinite(sim.data.qpos))
        window, peak = sim.meter.max_window, sim.peak_accel_g
        tumbled = rollout.tumbled(sim.max_tilt)
        head = self.scene.spec.part_index("head")
        head_window = sim.meter.max_part_window[head]
        head_touched = jnp.isfinite(sim.first_touch[head])
        info = state.info
        c = cfg.cost
        pitch_excess, tilt_excess = self._pitch_excess(sim), self._tilt_excess(sim)
        costs = (c.head_weight * (peak - info["peak_g"]) + c.tumble_penalty * (tumbled & ~info["tumbled"])
                 + c.head_contact_weight * (head_window - info["head_window"])
                 + c.head_touch_penalty * (head_touched & ~info["head_touched"])
                 + c.pitch_weight * (pitch_excess - info["pitch_excess"])
                 + c.tilt_weight * (tilt_excess - info["tilt_excess"]))
        reward = -(window - info["max_window"]) - info["cost_w"] * costs
        reward = jnp.where(finite, reward, 0.0).astype(jnp.float32)
        done = (~finite) | settled(sim, cfg.settle_speed) | (sim.data.time >= cfg.duration_s - 0.5 * self.scene.dt)
        # Per-step increments: Brax's episode metrics sum them to the fall's max impulse, head peak and tumble flag.
        metrics = {**state.metrics, "max_impulse": window - info["max_window"], "head_peak_g": peak - info["peak_g"],
                   "tumbled": (tumbled & ~info["tumbled"]).astype(jnp.float32)}
        info = {**info, "max_window": window, "peak_g": peak, "tumbled": tumbled, "head_window": head_window,
                "head_touched": head_touched, "pitch_excess": pitch_excess, "tilt_excess": tilt_excess, "sent": sent}
        obs, info = self._observe(sim, info)
        return state.replace(pipeline_state=sim, obs=obs, reward=reward, done=done.astype(jnp.float32),
                             metrics=metrics, info=info)
