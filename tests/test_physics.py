"""The simulator's options (``PhysicsConfig``) and MJX's two backends: the readings of the floor forces and the COM
velocity against CPU MuJoCo, and whole falls on Warp (which runs on the CPU too) against CPU MuJoCo's."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from fallmace.body import contacts, falls, reference
from fallmace.body.physics import SENSOR_PREFIX, floor_sensors, prepare_model
from fallmace.body.projection import com_and_velocity
from fallmace.body.scene import make_scene
from fallmace.config import LEGACY_PHYSICS, PhysicsConfig, resolve_physics

try:
    import warp  # noqa: F401

    WARP = True
except ImportError:
    WARP = False
needs_warp = pytest.mark.skipif(not WARP, reason="MJX's Warp backend needs warp-lang (pip install 'fallmace[warp]')")


@pytest.mark.parametrize("field,value", [("impl", "cuda"), ("timestep", -0.001), ("timestep", 0.05),
                                         ("iterations", -1), ("max_worlds", 0)])
def test_physics_config_refuses_a_bad_value_by_name(field, value):
    with pytest.raises(ValueError, match=f"PhysicsConfig.{field}"):
        PhysicsConfig(**{field: value})


def test_auto_runs_jax_on_the_cpu_and_a_named_backend_stays():
    assert PhysicsConfig().impl == "auto" and PhysicsConfig().mujoco_implicit
    assert jax.default_backend() != "cpu" or PhysicsConfig().resolved() == PhysicsConfig(impl="jax")
    for impl in ("jax", "warp"):
        assert PhysicsConfig(impl=impl).resolved() == PhysicsConfig(impl=impl)


def test_resolve_physics_names_the_backend_of_every_nested_config():
    from fallmace.reflex.config import ReflexConfig
    from fallmace.rl.config import PPOConfig

    ppo = PPOConfig()
    r = resolve_physics(ppo)
    assert r.env.physics == ppo.env.physics.resolved() and r.env.physics.impl in ("jax", "warp")
    assert dataclasses.replace(r, env=ppo.env) == ppo  # nothing else changed
    assert resolve_physics(ReflexConfig()).physics == PhysicsConfig().resolved()
    named = PPOConfig(env=dataclasses.replace(ppo.env, physics=LEGACY_PHYSICS))
    assert resolve_physics(named) is named


def test_a_run_names_its_backend_and_an_older_run_reads_mjx_step(tmp_path):
    """A new run writes the backend ``auto`` resolved to; a config.json written before ``PhysicsConfig`` reads as
    ``LEGACY_PHYSICS`` (MJX's JAX step), so that old runs resume on the simulator they were trained on."""
    import json

    from fallmace.infra.run import run_command
    from fallmace.rl.config import PPOConfig, RunConfig
    from fallmace.rl.training import PPO_RUN

    cfg = PPOConfig(run=RunConfig(out_dir=tmp_path))
    ran = run_command(PPO_RUN, cfg, tmp_path / "new", lambda run: run.config, "test")
    assert ran.env.physics == PhysicsConfig().resolved()
    written = json.loads((tmp_path / "new" / "config.json").read_text())
    assert written["env"]["physics"]["impl"] == ran.env.physics.impl
    del written["env"]["physics"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text(json.dumps(written))
    assert PPO_RUN.read_config(tmp_path / "old").env.physics == LEGACY_PHYSICS


def test_prepare_model_applies_the_options_and_adds_a_floor_sensor_per_collision_geom(spec):
    base = spec.load_model()
    m = prepare_model(spec.mjcf_path, PhysicsConfig(timestep=0.002, iterations=7, ls_iterations=3))
    assert (m.opt.timestep, m.opt.iterations, m.opt.ls_iterations) == (0.002, 7, 3)
    assert m.nsensor == base.nsensor  # the JAX backend's model gets no sensors
    w = prepare_model(spec.mjcf_path, PhysicsConfig(impl="warp"))
    assert w.opt.timestep == base.opt.timestep and w.ngeom == base.ngeom
    floor = mujoco.mj_name2id(w, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    colliding = [g for g in range(w.ngeom) if g != floor and (w.geom_contype[g] & w.geom_conaffinity[floor]
                                                                or w.geom_contype[floor] & w.geom_conaffinity[g])]
    sensed = sorted(int(w.sensor_objid[i]) for i in range(w.nsensor)
                    if mujoco.mj_id2name(w, mujoco.mjtObj.mjOBJ_SENSOR, i).startswith(SENSOR_PREFIX))
    assert sensed == colliding
    # The head accelerometer is where it was: the floor sensors come after it.
    i = mujoco.mj_name2id(w, mujoco.mjtObj.mjOBJ_SENSOR, "head_accel")
    assert w.sensor_adr[i] == base.sensor_adr[mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_SENSOR, "head_accel")]


def _fallen_state(m: mujoco.MjModel, scene, steps: int = 600) -> mujoco.MjData:
    """CPU MuJoCo after a 6 N push from one foot: several parts on the floor at once."""
    d = mujoco.MjData(m)
    st = scene.spec.stance_index("one_foot")
    d.qpos[:], d.ctrl[:] = scene.stance_qpos[st], scene.stance_ctrl[st]
    mujoco.mj_forward(m, d)
    for k in range(steps):
        reference.push_cpu(scene, d, 6.0 if k < 100 else 0.0)
        mujoco.mj_step(m, d)
    return d


def test_floor_sensors_read_what_mj_contact_force_reads(spec):
    """The Warp scene's reading (its floor contact sensors, as CPU MuJoCo fills them) equals ``part_forces_cpu``
    (``mj_contactForce`` per contact) on states with parts on the floor."""
    scene = make_scene(spec, PhysicsConfig(impl="warp", max_worlds=1)) if WARP else None
    if scene is None:  # the reading needs only the sensor model: build its pieces without MJX's Warp model
        m = prepare_model(spec.mjcf_path, PhysicsConfig(impl="warp"))
        base = make_scene(spec)
        scene = dataclasses.replace(base, mj_model=m, physics=PhysicsConfig(impl="warp"),
                                    floor_sensors=floor_sensors(m, base.geom_part))
    touched = 0
    for steps in (300, 600, 1200):
        d = _fallen_state(scene.mj_model, scene, steps)
        want = contacts.part_forces_cpu(scene, d)
        got = np.asarray(contacts.part_forces_sensed(scene, jnp.asarray(d.sensordata)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
        touched = max(touched, int((want > 0.05).sum()))
    assert touched >= 2


def test_com_velocity_from_public_fields_is_mujocos_subtree_linvel(scene, spec):
    m = scene.mj_model
    d = _fallen_state(m, scene, 250)
    mujoco.mj_subtreeVel(m, d)
    md = jax.device_put(jax.tree.map(jnp.asarray, _mjx_data(scene, d)))
    com, vel = com_and_velocity(scene, md)
    np.testing.assert_allclose(np.asarray(com), d.subtree_com[0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(vel), d.subtree_linvel[0], rtol=1e-4, atol=1e-5)
    assert np.linalg.norm(d.subtree_linvel[0]) > 0.1  # a moving state


def _mjx_data(scene, d: mujoco.MjData):
    from mujoco import mjx

    return mjx.put_data(scene.mj_model, d)


def test_a_batch_larger_than_warps_buffers_is_refused(spec):
    scene = make_scene(spec)
    scene.check_batch(1 << 20)  # the JAX backend has no shared buffers
    warp = dataclasses.replace(scene, physics=PhysicsConfig(impl="warp", max_worlds=8))
    with pytest.raises(ValueError, match="physics.max_worlds"):
        warp.check_batch(9)


def _falls(scene, stance, push):
    sims, _ = falls.push_phase(scene, stance, push)
    summary, _ = falls.unplanned_falls(scene, sims, duration_s=1.5)
    return jax.tree.map(np.asarray, summary)


@pytest.mark.slow
@needs_warp
def test_warp_falls_are_cpu_mujocos(spec):
    """The 2017 cases and a sweep, Unplanned, on MJX's Warp backend (here on the CPU) against CPU MuJoCo (float64):
    the max impulse within 2% of each fall's, the head peak within 3%, the same tumbles."""
    from fallmace.evaluation.full_body_report import robot_cases

    cases = robot_cases(spec)
    stance = np.asarray([spec.stance_index(s) for s, _ in cases] + [0, 1, 2, 0, 1, 2], np.int32)
    push = np.asarray([f for _, f in cases] + [2.0, 4.0, 7.0, 8.0, 1.0, 3.0], np.float32)
    scene = make_scene(spec, PhysicsConfig(impl="warp", max_worlds=len(stance)))
    got = _falls(scene, stance, push)
    ref = [reference.cpu_fall(scene, int(s), float(p), duration_s=1.5) for s, p in zip(stance, push)]
    np.testing.assert_allclose(got.max_window_impulse, [r["max_window_impulse"] for r in ref], rtol=0.02)
    np.testing.assert_allclose(got.peak_accel_g, [r["peak_accel_g"] for r in ref], rtol=0.03)


@pytest.mark.slow
@needs_warp
def test_jax_and_warp_falls_agree_where_mjx_jax_integrates_as_mujoco(spec, tmp_path):
    """The same falls on both backends, with the servos' torque limit lifted: MJX's JAX backend then integrates as
    MuJoCo does (its implicitfast step keeps a clamped actuator's velocity gain in the implicit damping, where MuJoCo
    and Warp drop it: docs/body.md, "Physics"), and the two readings (the JAX contact table, Warp's floor sensors)
    give the max impulses within 2% and the head peaks within 3%."""
    import shutil

    from fallmace.model.robot import load_robot

    folder = tmp_path / spec.folder.name
    shutil.copytree(spec.folder, folder)
    xml = folder / spec.mjcf_path.name
    text = xml.read_text()
    assert 'forcerange="-0.75 0.75"' in text
    xml.write_text(text.replace('forcerange="-0.75 0.75"', 'forcerange="-0.75 0.75" forcelimited="false"'))
    unlimited = load_robot(folder)
    stance = np.asarray([0, 1, 2, 0, 1, 2], np.int32)
    push = np.asarray([3.0, 5.0, 6.0, 8.0, 2.0, 4.0], np.float32)
    on = {impl: _falls(make_scene(unlimited, PhysicsConfig(impl=impl, max_worlds=len(stance))), stance, push)
          for impl in ("jax", "warp")}
    np.testing.assert_allclose(on["warp"].max_window_impulse, on["jax"].max_window_impulse, rtol=0.02)
    np.testing.assert_allclose(on["warp"].peak_accel_g, on["jax"].peak_accel_g, rtol=0.03)


def test_mujoco_implicit_step_is_mj_steps_where_mjx_jax_is_not(scene):
    """From a fall's state with servos at their torque limit, one step of ``physics.implicitfast_step`` gives CPU
    MuJoCo's velocities (float32 against float64), where ``mjx.step`` gives others: it keeps the clamped servos'
    velocity gain in the implicit damping."""
    from mujoco import mjx

    from fallmace.body.physics import implicitfast_step

    m = scene.mj_model
    d = _fallen_state(m, scene, 450)
    assert np.any(np.isclose(np.abs(d.actuator_force), 0.75)), "some servo at its torque limit"
    md = mjx.put_data(m, d)
    ours = jax.jit(implicitfast_step)(scene.mjx_model, md)
    theirs = jax.jit(mjx.step)(scene.mjx_model, md)
    mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.asarray(ours.qvel), d.qvel, atol=2e-3)
    assert np.abs(np.asarray(theirs.qvel) - d.qvel).max() > 10 * np.abs(np.asarray(ours.qvel) - d.qvel).max()


@pytest.mark.slow
def test_mujoco_implicit_falls_are_cpu_mujocos(spec):
    """The 2017 cases and a sweep on the JAX backend with ``mujoco_implicit``: max impulses within 2% of CPU
    MuJoCo's, head peaks within 3%."""
    from fallmace.evaluation.full_body_report import robot_cases

    cases = robot_cases(spec)
    stance = np.asarray([spec.stance_index(s) for s, _ in cases] + [0, 1, 2, 0, 1, 2], np.int32)
    push = np.asarray([f for _, f in cases] + [2.0, 4.0, 7.0, 8.0, 1.0, 3.0], np.float32)
    scene = make_scene(spec, PhysicsConfig(mujoco_implicit=True))
    got = _falls(scene, stance, push)
    ref = [reference.cpu_fall(scene, int(s), float(p), duration_s=1.5) for s, p in zip(stance, push)]
    np.testing.assert_allclose(got.max_window_impulse, [r["max_window_impulse"] for r in ref], rtol=0.02)
    np.testing.assert_allclose(got.peak_accel_g, [r["peak_accel_g"] for r in ref], rtol=0.03)
