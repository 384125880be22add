"""A fall reflex: per stance, a short schedule of joint-target keyframes played from the moment the robot falls.

The reflex is a joint-space controller (``rollout.Controller``) with no model
of the fall: it holds the stance until the projected state is falling
(``controllers.is_falling``, the detector the MACE policy uses), then sets the
actuators' targets to keyframe 0, then keyframe 1, and so on, holding the last
one. Its ``triggers`` (one per stance) say when each keyframe starts: ``"time"``, ``delays[0]``
s after the onset, keyframe 1 ``delays[1]`` s later, and so on (open loop);
``"pitch"``, once the torso's pitch (the IMU's, ``rollout.FallSim.pitch``: 0
upright, forward positive) has reached ``delays[0]`` rad, keyframe 1 at
``delays[0] + delays[1]`` rad, and so on (the reflex reads how far the body
has turned, so a fast fall and a slow one meet the floor in the same pose);
``"push"``, at ``delays[0]`` s, ``delays[0] + delays[1]`` s, ... after the push
began (the disturbance the IMU senses first; time 0 of a fall), but never
before the fall is detected. A keyframe once started stays started. A keyframe is an
offset (rad) of each of the robot's sagittal joint groups (``robot.toml``'s
feasibility groups: hip pitch, knee and ankle pitch per leg, shoulder and
elbow shared by the arms, mirrored as ``ik.Kinematics`` mirrors them) from the
targets that held the start pose. The schedule is found by
``reflex.search`` (the cross-entropy method over batched MJX falls) and
stored as ``reflex.npz``: two arrays and a JSON meta, read here and by the
numpy deployment (``fallmace.deploy.reflex``) alike.
"""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.body import falls, ik
from fallmace.body.controllers import is_falling
from fallmace.body.projection import project
from fallmace.body.rollout import FallSim
from fallmace.body.scene import Scene
from fallmace.deploy.reflex import REFLEX_FORMAT, TRIGGERS, ReflexSchedule, stance_triggers
from fallmace.infra.export_format import export_writer
from fallmace.infra.storage import atomic_write

REFLEX_FILE = "reflex.npz"
"""The schedule's file in a fallmace reflex run directory."""



@struct.dataclass
class Reflex:
    """The schedule of every stance (numpy or JAX arrays)."""

    poses: jax.Array
    """(S, K, G) keyframe offsets of the joint groups from the start pose's targets (rad), per stance."""
    delays: jax.Array
    """(S, K) s (``trigger`` "time"): keyframe 0 starts ``delays[0]`` after the onset, keyframe k ``delays[k]`` after
    keyframe k - 1; rad ("pitch"): keyframe k starts at the torso pitch ``delays[0] + ... + delays[k]``; s ("push"):
    keyframe k starts ``delays[0] + ... + delays[k]`` after the push began, once the fall is detected."""
    triggers: tuple[str, ...] = struct.field(pytree_node=False, default=("time",))
    """(S,) per stance, what starts its keyframes (``fallmace.deploy.reflex.TRIGGERS``); one name: every stance's."""

    def trigger_codes(self, n_stances: int) -> np.ndarray:
        """(S,) int32 each stance's trigger as its index in ``TRIGGERS`` (the controller's ``ReflexState.trigger``)."""
        return trigger_codes(self.triggers, n_stances)


def trigger_codes(triggers, n_stances: int) -> np.ndarray:
    """(S,) int32 the index in ``TRIGGERS`` of each stance's trigger (``triggers``: one name, or one per stance)."""
    return np.asarray([TRIGGERS.index(n) for n in stance_triggers(list(triggers), n_stances)], np.int32)


@struct.dataclass
class ReflexState:
    """One fall's reflex (its stance's schedule, as actuator targets) and its onset."""

    targets: jax.Array
    """(K, nu) the keyframes' actuator targets."""
    starts: jax.Array
    """(K,) each keyframe's start: after the onset (s), the torso pitch (rad), or after the push began (s), as the
    trigger says."""
    onset: jax.Array
    """Time the fall was detected (s; inf until then)."""
    reached: jax.Array
    """The last keyframe started (-1: none yet)."""
    trigger: jax.Array
    """What starts the keyframes: the index of the fall's stance's trigger in ``TRIGGERS`` (int32)."""


@struct.dataclass
class ReflexInputs:
    """What the reflex reads besides its state: the fall detector's g (static)."""

    gravity: float = struct.field(pytree_node=False, default=9.8)
    """The abstract model's g (m/s^2) that ``is_falling`` judges the projected state by."""


def reflex_state(kin: ik.Kinematics, qpos0, ctrl0, poses, delays, trigger=0) -> ReflexState:
    """The state of one fall started from ``qpos0`` (nq,) held by ``ctrl0`` (nu,), with its schedule ``poses`` (K, G),
    ``delays`` (K,) and ``trigger`` (its index in ``TRIGGERS``): each keyframe's targets are ``ctrl0`` moved by the
    groups' offsets, the groups' values kept within the joints' limits."""
    z0 = ik.group_values(kin, qpos0)
    lo, hi = jnp.asarray(kin.lo, z0.dtype), jnp.asarray(kin.hi, z0.dtype)
    at = lambda z: ik.actuator_targets(kin, qpos0, z)  # noqa: E731
    targets = jax.vmap(lambda off: ctrl0 + (at(jnp.clip(z0 + off, lo, hi)) - at(z0)))(jnp.asarray(poses, z0.dtype))
    starts = jnp.cumsum(jnp.maximum(jnp.asarray(delays, z0.dtype), 0.0))
    return ReflexState(targets=targets, starts=starts, onset=jnp.asarray(jnp.inf, z0.dtype), reached=jnp.int32(-1),
                       trigger=jnp.asarray(trigger, jnp.int32))


def reflex_control(scene: Scene, sim: FallSim, cs: ReflexState, inputs: ReflexInputs):
    """Hold the start pose until the fall is detected, then the keyframe that has started last."""
    falling = is_falling(project(scene, sim.data, sim.contact), inputs.gravity)
    onset = jnp.where(jnp.isinf(cs.onset) & falling, sim.data.time, cs.onset)
    t = sim.data.time
    # "time": from the onset; "pitch" and "push": the keyframes' own clock (a fall's time 0 is the push's start),
    # read once the fall is detected
    clock = jnp.where(cs.trigger == TRIGGERS.index("pitch"), sim.pitch, t)
    begun = jnp.where(cs.trigger == TRIGGERS.index("time"), t >= onset + cs.starts, (t >= onset) & (clock >= cs.starts))
    k = jnp.maximum(cs.reached, jnp.sum(begun) - 1).astype(jnp.int32)
    targets = jnp.where(k >= 0, cs.targets[jnp.maximum(k, 0)], sim.ctrl0)
    return targets, cs.replace(onset=onset, reached=k)


def reflex_falls(scene: Scene, kin: ik.Kinematics, reflex: Reflex, sims, stance, gravity: float = 9.8, **kw):
    """The reflex from the pushed falls ``sims`` (their stances ``stance`` (B,)) on: (summaries, traces)."""
    stance = jnp.asarray(stance, jnp.int32)
    poses, delays = jnp.asarray(reflex.poses)[stance], jnp.asarray(reflex.delays)[stance]
    codes = jnp.asarray(reflex.trigger_codes(np.shape(reflex.poses)[0]))[stance]
    cs = jax.vmap(lambda q, c, p, d, g: reflex_state(kin, q, c, p, d, g))(sims.qpos0, sims.ctrl0, poses, delays, codes)
    inputs = ReflexInputs(gravity=gravity)
    return falls.continue_falls(scene, reflex_control, sims, cs, inputs=inputs, **kw)


def group_names(scene: Scene) -> list[str]:
    """Each joint group's name: its joints joined by '+'."""
    return ["+".join(g) for g in scene.spec.sampler.joint_groups]


def file_trigger(triggers) -> str | list[str]:
    """The file's ``trigger``: one name when every stance has the same (as files before per-stance triggers), else
    the list."""
    triggers = list(triggers)
    return triggers[0] if len(set(triggers)) == 1 else triggers


def save(path, scene: Scene, kin: ik.Kinematics, reflex: Reflex, extra: dict | None = None) -> None:
    """Write ``reflex.npz`` atomically: the schedule, its actuator target offsets at each stance's keyframe (the
    numpy deployment's), and a meta naming the robot, its stances and the joint groups."""
    meta = {"format": REFLEX_FORMAT, "robot": scene.spec.name, "stances": [s.name for s in scene.spec.stances],
            "groups": group_names(scene), "trigger": file_trigger(reflex.triggers), **(extra or {})}
    poses, delays = np.asarray(reflex.poses, np.float32), np.asarray(reflex.delays, np.float32)
    at_stance = jax.vmap(lambda q, c, p, d: reflex_state(kin, q, c, p, d).targets)
    targets = np.asarray(at_stance(jnp.asarray(scene.stance_qpos, jnp.float32), jnp.asarray(scene.stance_ctrl, jnp.float32),
                                   poses, delays))
    offsets = (targets - np.asarray(scene.stance_ctrl, np.float32)[:, None]).astype(np.float32)
    atomic_write(path, export_writer({"poses": poses, "delays": delays, "offsets": offsets}, meta))


def file_of(path) -> pathlib.Path:
    """The reflex.npz that ``path`` names: a run directory's (fallmace reflex, fallmace merge-reflex), else the file."""
    path = pathlib.Path(path)
    return path / REFLEX_FILE if path.is_dir() else path


def load(path, scene: Scene | None = None) -> tuple[Reflex, dict]:
    """(reflex, meta) of a ``reflex.npz`` or a run directory's (``file_of``); refused with a clear message if
    unreadable, of another format, of inconsistent shapes, or (with ``scene``) written for another robot, stance
    list or joint groups."""
    path = file_of(path)
    sched = ReflexSchedule.load(path)
    meta = sched.meta
    if scene is not None:
        mine = (scene.spec.name, [st.name for st in scene.spec.stances], group_names(scene))
        if (meta["robot"], meta["stances"], meta["groups"]) != mine:
            raise ValueError(f"{path} was written for robot {meta['robot']!r} (stances {meta['stances']}, groups "
                             f"{meta['groups']}), not {mine[0]!r} (stances {mine[1]}, groups {mine[2]})")
    return Reflex(poses=sched.poses, delays=sched.delays, triggers=tuple(sched.triggers)), meta
