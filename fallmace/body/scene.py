"""The falling scene of a robot in MJX: the MuJoCo model, the indices the rollouts need, the push.

Everything here is read from the robot's MJCF and ``robot.toml`` (through
``RobotSpec``): which collision geom belongs to which contact body part, the
body-part sites, the push site on the torso, the head accelerometer and the
stances' keyframes.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from fallmace.body.physics import FloorSensors, PhysicsConfig, constraint_rows_per_world, floor_sensors, prepare_model
from fallmace.model.robot import RobotSpec
from fallmace.sim.robot import FLOOR_GEOM, IMU_SENSOR, PUSH_SITE, RobotIndices, robot_indices  # noqa: F401


@dataclasses.dataclass(frozen=True, eq=False)
class Scene(RobotIndices):
    """A robot's MJX scene and its static indices (``RobotIndices``, numpy; hashable by identity for jit)."""

    spec: RobotSpec
    mj_model: mujoco.MjModel
    """The MuJoCo model with ``physics``'s options (and, for Warp, its floor contact sensors)."""
    mjx_model: mjx.Model
    """The simulated model, on ``physics.impl``'s backend."""
    kin_model: mjx.Model
    """The same on MJX's JAX backend, for kinematics-only queries (IK, a pose's contact points)."""
    physics: PhysicsConfig
    floor_sensors: FloorSensors
    """Warp: where ``sensordata`` holds each collision geom's floor contacts (empty for JAX)."""

    @property
    def n_parts(self) -> int:
        return len(self.spec.parts)

    @property
    def impl(self) -> str:
        return self.physics.impl

    def make_data(self) -> mjx.Data:
        """A fresh ``mjx.Data`` of one fall (vmap what uses it for a batch). For Warp its contact buffers hold
        ``physics.max_worlds`` worlds; the template is made once per scene."""
        return mjx.make_data(self.mjx_model) if self.impl == "jax" else self._warp_data

    @functools.cached_property
    def _warp_data(self) -> mjx.Data:
        n = self.floor_sensors.contacts_per_world
        with jax.ensure_compile_time_eval():  # concrete arrays, also when first asked for inside a trace
            return mjx.make_data(self.mj_model, impl="warp", naconmax=n * self.physics.max_worlds,
                                 njmax=constraint_rows_per_world(self.mj_model, n))

    def check_batch(self, n: int) -> None:
        """Refuse a batch of ``n`` falls larger than Warp's contact buffers (``physics.max_worlds``)."""
        if self.impl == "warp" and n > self.physics.max_worlds:
            raise ValueError(f"a batch of {n} falls is more than physics.max_worlds = {self.physics.max_worlds} "
                             f"(Warp's contact buffers); raise --physics.max-worlds")


def make_scene(spec: RobotSpec, physics: PhysicsConfig | None = None) -> Scene:
    """The scene of ``spec``'s MJCF (its indices: ``sim.robot.robot_indices``) on ``physics``'s backend and options
    (default: ``PhysicsConfig()``, ``auto`` resolved; the MJCF's options)."""
    physics = (PhysicsConfig() if physics is None else physics).resolved()
    m = prepare_model(spec.mjcf_path, physics)
    ix = robot_indices(spec, m)
    kin_model = mjx.put_model(m)
    if physics.impl == "warp":
        import warp

        warp.config.log_level = warp.LOG_WARNING  # no line per kernel module loaded (hundreds per rollout compiled)
    sim_model = kin_model if physics.impl == "jax" else quiet_iteration_limits(mjx.put_model(m, impl="warp"))
    sensors = floor_sensors(m, ix.geom_part)
    return Scene(spec=spec, mj_model=m, mjx_model=sim_model, kin_model=kin_model, physics=physics,
                 floor_sensors=sensors, **{f.name: getattr(ix, f.name) for f in dataclasses.fields(RobotIndices)})


def quiet_iteration_limits(model: mjx.Model) -> mjx.Model:
    """A Warp model that does not print when the solver stops at its iteration limit: the MJCF's 4 iterations are a
    chosen budget (CPU MuJoCo stops there as silently), while buffer overflows still print."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    impl = model.opt._impl
    quiet = int(impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
    return model.replace(opt=model.opt.replace(_impl=impl.replace(warn_overflow=quiet)))


def push_direction(scene: Scene, angle) -> jax.Array:
    """(3,) the horizontal unit vector ``angle`` rad from the robot's forward axis, turning left (about up)."""
    fw, up = jnp.asarray(scene.forward, jnp.float32), jnp.asarray(scene.up, jnp.float32)
    return jnp.cos(angle) * fw + jnp.sin(angle) * jnp.cross(up, fw)


def push_wrench(scene: Scene, d: mjx.Data, force, offset=None, direction=None) -> jax.Array:
    """xfrc_applied (nbody, 6) for a push of ``force`` N at the push site along ``direction`` (3,) (default the
    robot's forward axis), the point moved by ``offset`` (3,) m in the world if given."""
    direction = jnp.asarray(scene.forward, jnp.float32) if direction is None else direction
    f = jnp.asarray(force) * direction
    point = d.site_xpos[scene.push_site] + (0.0 if offset is None else offset)
    arm = point - d.xipos[scene.push_body]
    wrench = jnp.concatenate([f, jnp.cross(arm, f)])
    return jnp.zeros((scene.mj_model.nbody, 6)).at[scene.push_body].set(wrench)
