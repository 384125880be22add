"""A pushed fall in CPU MuJoCo (float64), the controller called as a robot calls it: numpy alone, one thread.

``run_fall`` steps the MJCF at its own time step (the servo loop, 1 ms on the
BioloidGP) and asks the controller for joint targets at every step from what a
robot senses (``Sensors.observe``: the encoders, the torso IMU's orientation and
gyro, the head accelerometer, the feet's touch sensors, and the state estimate
that the joint policy's observation holds: the current contact and the
projected abstract state); a ``JointPolicyController`` queries its policy at the
policy's control rate and holds or low-passes its targets in between, as on the
robot (``deploy.joint_policy.GuardedJointPolicy``). An optional action delay
and sensor noise make the robot less ideal than its model. It measures what the
MJX evaluation measures (``evaluation.full_body``), with the same definitions:
the max 20 ms impulse and each part's, the head's peak acceleration, the
tumble (the torso past 180° about any horizontal axis), the parts' first floor
contacts and whether the head part landed; and the time of every policy query.

The MJX side runs the same falls in ``body.rollout`` (float32, batched); the
sim-to-sim comparison (``sim.compare``) puts the two side by side.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections import deque

import mujoco
import numpy as np

from fallmace.config import ModelConfig
from fallmace.deploy.joint_policy import GuardedJointPolicy, JointPolicy
from fallmace.deploy.reflex import ReflexSchedule
from fallmace.model.robot import RobotSpec
from fallmace.sim import metrics
from fallmace.sim.robot import RobotIndices, part_forces, push_direction, robot_indices

MODEL_FIELDS = ("body_mass", "body_inertia", "body_ipos", "geom_friction", "actuator_gainprm", "actuator_biasprm",
                "dof_damping", "dof_armature")
"""The model fields a perturbed fall replaces (``body.dynamics.Perturbation``; ``dyn_<field>`` in a
``random_falls.npz``)."""


@dataclasses.dataclass(frozen=True)
class FallStart:
    """One pushed fall's start: ``falls.Starts``'s fields for one fall (numpy), and optionally its perturbed
    robot (``model`` fields, ``mass`` kg, ``delay_steps``)."""

    stance: int
    push: float
    """Push force (N)."""
    push_s: float
    """Push duration (s)."""
    qpos: np.ndarray
    ctrl: np.ndarray
    push_offset: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    push_angle: float = 0.0
    """The push's direction from the forward axis, turning left (rad)."""
    model: dict | None = None
    """Perturbed model fields (``MODEL_FIELDS``), or None: the MJCF's."""
    mass: float | None = None
    delay_steps: int = 0


class CpuRobot:
    """A robot folder's MuJoCo model (CPU, float64) and the indices its falls read."""

    def __init__(self, spec: RobotSpec):
        self.spec = spec
        self.model = spec.load_model()
        self.ix: RobotIndices = robot_indices(spec, self.model)
        m = self.model
        act = m.actuator_trnid[:, 0]
        self.act_qadr, self.act_dadr = m.jnt_qposadr[act], m.jnt_dofadr[act]
        self.free_dof = int(m.jnt_dofadr[m.body_jntadr[self.ix.torso_body]])
        self.successors = np.asarray(spec.successors, bool)
        self.n_parts = len(spec.parts)
        self.feet = self.feet_parts()

    def feet_parts(self) -> np.ndarray:
        """The parts that touch the floor in some stance at rest (``rl.env.feet_parts``)."""
        d = mujoco.MjData(self.model)
        touching = np.zeros(self.n_parts, bool)
        for st in range(len(self.spec.stances)):
            d.qpos[:], d.ctrl[:] = self.ix.stance_qpos[st], self.ix.stance_ctrl[st]
            mujoco.mj_forward(self.model, d)
            touching |= part_forces(self.ix, self.model, d)[:-1] > metrics.TOUCH_N
        return np.flatnonzero(touching)

    def sweep_start(self, stance: int, push: float, push_s: float = 0.1) -> FallStart:
        """The plain start: the stance's keyframe pushed forward at the push site (``falls.starts``)."""
        return FallStart(stance=stance, push=float(push), push_s=push_s, qpos=self.ix.stance_qpos[stance].copy(),
                         ctrl=self.ix.stance_ctrl[stance].copy())

    def model_for(self, start: FallStart) -> mujoco.MjModel:
        """The MJCF's model, or a copy with the start's perturbed fields."""
        if start.model is None:
            return self.model
        m = copy.copy(self.model)
        for f in MODEL_FIELDS:
            getattr(m, f)[:] = np.asarray(start.model[f], np.float64)
        return m


class Sensors:
    """One fall's sensing: the contact tracker (``rollout.step``'s) and the observation of ``rl.env.observe``."""

    def __init__(self, robot: CpuRobot, m: mujoco.MjModel, d: mujoco.MjData, stance: int, ctrl0: np.ndarray):
        self.robot, self.m, self.d = robot, m, d
        self.stance = int(stance)
        self.contact = int(robot.spec.stances[stance].contact)
        self.pitch = self.raw_pitch()
        """The torso's pitch (rad, forward positive), unwrapped (``rollout.FallSim.pitch``)."""
        self.ctrl0 = np.asarray(ctrl0, np.float64)
        self.forces = part_forces(robot.ix, m, d)
        self.touching0 = self.forces > metrics.TOUCH_N
        self.first_touch = np.full(robot.n_parts + 1, np.inf)

    def update(self) -> None:
        """After a physics step: the parts' forces, their first touches and the current contact (a landing part that
        succeeds it in the contact graph, the lowest index if two land in one step)."""
        self.forces = part_forces(self.robot.ix, self.m, self.d)
        touch = self.forces > metrics.TOUCH_N
        landed = touch & ~self.touching0 & np.isinf(self.first_touch)
        landed[-1] = False
        self.first_touch[landed] = self.d.time
        stopper = landed[:-1] & self.robot.successors[self.contact]
        if stopper.any():
            self.contact = int(np.argmax(stopper))
        raw = self.raw_pitch()
        self.pitch += (raw - self.pitch + np.pi) % (2 * np.pi) - np.pi

    def raw_pitch(self) -> float:
        """The torso's pitch in (-pi, pi] (``rollout.torso_pitch``)."""
        ix = self.robot.ix
        up_axis = self.d.xmat[ix.torso_body].reshape(3, 3)[:, 2]
        return float(np.arctan2(up_axis @ ix.forward, up_axis @ ix.up))

    def projected(self) -> np.ndarray:
        """(theta1 rad, dtheta1 rad/s, r1 m, dr1 m/s) of the COM about the current contact's point in the sagittal
        plane (``body.projection.project``), from the kinematics a robot's estimator computes."""
        m, d, ix = self.m, self.d, self.robot.ix
        mass = m.body_mass
        ref = d.subtree_com[m.body_rootid]
        vel = d.cvel[:, 3:] + np.cross(d.cvel[:, :3], d.xipos - ref)
        com, u3 = d.subtree_com[0], (mass[:, None] * vel).sum(0) / mass.sum()
        p = d.site_xpos[ix.part_sites[self.contact]].mean(0)
        v = np.asarray([(com - p) @ ix.forward, (com - p) @ ix.up])
        u = np.asarray([u3 @ ix.forward, u3 @ ix.up])
        r1 = float(np.linalg.norm(v))
        return np.asarray([np.arctan2(v[0], v[1]), (v[1] * u[0] - v[0] * u[1]) / r1**2, r1, (v @ u) / r1])

    def observe(self) -> np.ndarray:
        """The joint policy's observation (``rl.env.observe``'s layout, float64)."""
        r, d = self.robot, self.d
        q, dq = d.qpos[r.act_qadr], d.qvel[r.act_dadr]
        gravity = d.xmat[r.ix.torso_body].reshape(3, 3).T @ np.asarray([0.0, 0.0, -1.0])
        gyro = d.qvel[r.free_dof + 3: r.free_dof + 6]
        accel = d.sensordata[r.ix.imu_adr: r.ix.imu_adr + 3] / metrics.GRAVITY
        touch = (self.forces[r.feet] > metrics.TOUCH_N).astype(np.float64)
        th, dth, r1, dr1 = self.projected()
        contact = np.zeros(r.n_parts)
        contact[self.contact] = 1.0
        obs = np.concatenate([q - self.ctrl0, 0.1 * dq, gravity, 0.1 * gyro, accel, touch, [d.time], contact,
                              [th, 0.1 * dth, 5.0 * r1, dr1]])
        return np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)


class Unplanned:
    """The start pose held."""

    name = "unplanned"

    def reset(self, sensors: Sensors) -> None:
        self.ctrl0 = sensors.ctrl0.copy()

    def __call__(self, sensors: Sensors, noise) -> tuple[np.ndarray, bool]:
        return self.ctrl0, False


class JointPolicyController:
    """A joint-space policy export with its guards (``GuardedJointPolicy``; ``guards`` False: the policy as
    trained, its trained target filter kept), queried at its control rate."""

    name = "joint"

    def __init__(self, policy: JointPolicy, guards: bool = True, **guard_kw):
        self.policy, self.guards, self.guard_kw = policy, guards, guard_kw

    def reset(self, sensors: Sensors) -> None:
        obs = sensors.observe()
        kw = self.guard_kw if self.guards else {"onset_tilt": 0.0, "hold_after_s": float("inf"), "filter_tau": 0.0,
                                                "filter_from": "onset"}
        self.guarded = GuardedJointPolicy(self.policy, sensors.ctrl0, obs[self.policy.gravity_slice], **kw)

    def __call__(self, sensors: Sensors, noise) -> tuple[np.ndarray, bool]:
        obs = noise(sensors.observe())
        before = self.guarded.next_query_s
        targets = self.guarded.targets(obs, sensors.d.time)
        return targets, self.guarded.next_query_s != before


class ReflexController:
    """A fall reflex (``deploy.reflex.ReflexSchedule``): the start pose until the projected abstract state falls
    (``body.controllers.is_falling``, judged by the abstract model's g), then each keyframe once started, by the
    time since that onset, the torso's pitch or the time since the push, as the stance's trigger says."""

    name = "reflex"

    def __init__(self, schedule: ReflexSchedule, gravity: float = ModelConfig().gravity):
        self.schedule, self.gravity = schedule, float(gravity)

    def reset(self, sensors: Sensors) -> None:
        self.stance = sensors.robot.spec.stances[sensors.stance].name
        self.onset, self.reached = np.inf, -1
        self.ctrl0 = sensors.ctrl0.copy()

    def __call__(self, sensors: Sensors, noise) -> tuple[np.ndarray, bool]:
        th, dth, r1, _ = sensors.projected()
        energy = 0.5 * dth**2 > self.gravity * (1.0 - np.cos(th)) / r1
        t = sensors.d.time
        if np.isinf(self.onset) and dth > 0 and (th >= 0 or energy):
            self.onset = t
        before = self.reached
        self.reached = self.schedule.keyframe(self.stance, t - self.onset if np.isfinite(self.onset) else -1.0,
                                              sensors.pitch, self.reached, t)
        targets = self.ctrl0 if self.reached < 0 else self.schedule.targets(self.stance, self.ctrl0, self.reached)
        return targets, self.reached != before


def push_wrench(robot: CpuRobot, d: mujoco.MjData, force: float, offset, direction) -> np.ndarray:
    """The (6,) wrench on the push body of a push of ``force`` N along ``direction`` at the push site moved by
    ``offset`` (m, world) (``body.scene.push_wrench``)."""
    f = force * direction
    arm = d.site_xpos[robot.ix.push_site] + offset - d.xipos[robot.ix.push_body]
    return np.concatenate([f, np.cross(arm, f)])


def run_fall(robot: CpuRobot, controller, start: FallStart, duration_s: float = 1.5, hold_s: float = 0.1,
             obs_noise: float = 0.0, delay_s: float = 0.0, rng: np.random.Generator | None = None,
             trace: bool = False) -> dict:
    """One fall from ``start``: the start pose held for ``hold_s`` s (the push phase every controller of the MJX
    evaluation shares), then ``controller`` until ``duration_s``. ``obs_noise``: Gaussian noise of this std on the
    observation's sensed entries (``rl.config.EnvConfig.obs_noise``); ``delay_s``: the servos receive each target
    that much later (added to the start's own delay). Returns the metrics, the query times (s, wall) and, with
    ``trace``, the time and qpos of every step."""
    m = robot.model_for(start)
    d = mujoco.MjData(m)
    d.qpos[:], d.ctrl[:] = start.qpos, start.ctrl
    mujoco.mj_forward(m, d)
    sensors = Sensors(robot, m, d, start.stance, start.ctrl)
    controller.reset(sensors)
    rng = np.random.default_rng(0) if rng is None else rng
    sensed = 2 * m.nu + 9

    def noise(obs):
        if obs_noise <= 0:
            return obs
        return np.concatenate([obs[:sensed] + obs_noise * rng.standard_normal(sensed), obs[sensed:]])

    delay = start.delay_steps + int(round(delay_s / m.opt.timestep))
    sent = deque([np.asarray(start.ctrl, np.float64)] * (delay + 1), maxlen=delay + 1)
    direction = push_direction(robot.ix.forward, robot.ix.up, start.push_angle)
    offset = np.asarray(start.push_offset, np.float64)
    mass = robot.ix.mass if start.mass is None else float(start.mass)
    n = int(round(duration_s / m.opt.timestep))
    hold = int(round(hold_s / m.opt.timestep))
    totals, shares = np.zeros(n), np.zeros((n, robot.n_parts + 1))
    peak_g, tilt = 0.0, metrics.tilt_step(d.xmat[robot.ix.torso_body].reshape(3, 3)[:, 2], robot.ix.forward,
                                          robot.ix.up, np.zeros(2))
    max_tilt = float(np.linalg.norm(tilt))
    queries, times, qpos = [], [], []
    for k in range(n):
        if k < hold:
            targets = start.ctrl
        else:
            t0 = time.perf_counter()
            targets, queried = controller(sensors, noise)
            if queried:
                queries.append(time.perf_counter() - t0)
        sent.append(np.asarray(targets, np.float64))
        d.ctrl[:] = sent[0]
        d.xfrc_applied[:] = 0.0
        if d.time < start.push_s:
            d.xfrc_applied[robot.ix.push_body] = push_wrench(robot, d, start.push, offset, direction)
        mujoco.mj_step(m, d)
        sensors.update()
        totals[k] = sensors.forces.sum()
        shares[k] = sensors.forces / totals[k] if totals[k] > 0 else 0.0
        peak_g = max(peak_g, float(np.linalg.norm(d.sensordata[robot.ix.imu_adr: robot.ix.imu_adr + 3])) / metrics.GRAVITY)
        tilt = metrics.tilt_step(d.xmat[robot.ix.torso_body].reshape(3, 3)[:, 2], robot.ix.forward, robot.ix.up, tilt)
        max_tilt = max(max_tilt, float(np.linalg.norm(tilt)))
        if trace:
            times.append(d.time)
            qpos.append(d.qpos.copy())
    j = metrics.step_impulses(totals, mass, metrics.GRAVITY, m.opt.timestep)
    part_window = metrics.window_sums(j[:, None] * shares, m.opt.timestep).max(0)
    head = robot.spec.part_names.index("head") if "head" in robot.spec.part_names else None
    out = {"max_impulse": float(metrics.window_sums(j, m.opt.timestep).max()), "part_window_impulse": part_window,
           "head_peak_g": peak_g, "max_tilt": max_tilt, "tumbled": bool(max_tilt > metrics.TUMBLE_TILT),
           "first_touch": sensors.first_touch.copy(),
           "head_contact": head is not None and bool(np.isfinite(sensors.first_touch[head])),
           "query_s": np.asarray(queries)}
    out["contacts"] = sequence_text(robot.spec.part_names, sensors.first_touch, part_window)
    if trace:
        out["time"], out["qpos"] = np.asarray(times), np.asarray(qpos)
    return out


def sequence_text(names, first_touch, part_window) -> str:
    """'hands 0.56 > head 0.54': parts in order of first floor contact, with their impulses
    (``evaluation.full_body.sequence_text``)."""
    order = [k for k in np.argsort(first_touch) if np.isfinite(first_touch[k]) and k < len(names)]
    items = [f"{names[k]} {part_window[k]:.2f}" for k in order]
    return " > ".join(items) if items else "(no new contact)"


def starts_from_file(arrays: dict) -> list[FallStart]:
    """The starts of a ``random_falls.npz`` (an MJX evaluation's randomised set, with its perturbed robots)."""
    n = len(arrays["stance"])
    dyn = "dyn_body_mass" in arrays
    out = []
    for i in range(n):
        model = {f: arrays[f"dyn_{f}"][i] for f in MODEL_FIELDS} if dyn else None
        out.append(FallStart(stance=int(arrays["stance"][i]), push=float(arrays["push"][i]),
                             push_s=float(arrays["push_s"][i]), qpos=np.asarray(arrays["qpos"][i], np.float64),
                             ctrl=np.asarray(arrays["ctrl"][i], np.float64),
                             push_offset=np.asarray(arrays["push_offset"][i], np.float64),
                             push_angle=float(arrays["push_angle"][i]), model=model,
                             mass=float(arrays["dyn_mass"][i]) if dyn else None,
                             delay_steps=int(arrays["dyn_delay"][i]) if dyn else 0))
    return out
