"""The joint-space fall environment and its PPO policy: reset/step, the reward's telescoping, pushes in any direction,
a tiny PPO run that must lower the fixed falls' impulse, and the numpy export's parity with Brax and the JAX controller."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.body import falls
from fallmace.rl.config import PPO_PRESETS, EnvConfig

QUICK = PPO_PRESETS["quick"][1]


@pytest.fixture(scope="module")
def scene():
    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    return make_scene(load_robot("bioloidgp"))


@pytest.fixture(scope="module")
def env(scene):
    from fallmace.rl.env import FallEnv

    return FallEnv(scene, QUICK.env)


def test_env_resets_and_steps_batched_without_nan_and_its_return_is_minus_the_max_impulse(env):
    """vmapped and jitted reset/step over random actions for a whole episode (12 control steps of 40 physics steps):
    finite observations, and the rewards sum to minus the meter's max 20 ms impulse of the same falls."""
    n = 6
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    state = reset(jax.random.split(jax.random.PRNGKey(3), n))
    assert state.obs.shape == (n, env.observation_size)
    total = np.zeros(n)
    key = jax.random.PRNGKey(4)
    for _ in range(env.episode_steps):
        key, sub = jax.random.split(key)
        state = step(state, jax.random.uniform(sub, (n, env.action_size), minval=-1.0, maxval=1.0))
        assert np.all(np.isfinite(np.asarray(state.obs)))
        total += np.asarray(state.reward)
    sim = state.pipeline_state
    assert np.all(np.asarray(state.done) == 1.0)  # the time limit (or the fall settled)
    np.testing.assert_allclose(total, -np.asarray(sim.meter.max_window), rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(sim.meter.max_window) > 0.1)  # they fell: a real impulse, not an empty meter


def test_push_direction_turns_the_push(scene):
    """A push at +90 degrees moves the robot to its left (the up x forward axis), one at 0 straight forward."""
    start = falls.starts_from(scene, jnp.zeros(2, jnp.int32), jnp.full(2, 6.0), 0.1)
    start = start.replace(push_angle=jnp.asarray([0.0, np.pi / 2]))
    sims, _ = falls.push_starts(scene, start, 0.1)
    moved = np.asarray(sims.data.qpos[:, :3] - start.qpos[:, :3])
    fw, up = np.asarray(scene.forward), np.asarray(scene.up)
    left = np.cross(up, fw)
    assert moved[0] @ fw > 5 * abs(moved[0] @ left)
    assert moved[1] @ left > 5 * abs(moved[1] @ fw)


def test_random_push_angles_cover_the_range_and_leave_the_forward_draws_alone(scene):
    from fallmace.config import RandomFallsConfig

    key = jax.random.PRNGKey(7)
    fwd = falls.random_starts(scene, key, 64, RandomFallsConfig())
    anyd = falls.random_starts(scene, key, 64, RandomFallsConfig(push_angle_max=np.pi))
    assert np.all(np.asarray(fwd.push_angle) == 0)
    a = np.asarray(anyd.push_angle)
    assert a.min() < -2.0 and a.max() > 2.0 and np.all(np.abs(a) <= np.pi)
    np.testing.assert_array_equal(np.asarray(fwd.push), np.asarray(anyd.push))  # the other draws are unchanged


def test_env_config_refuses_bad_values():
    with pytest.raises(ValueError, match="EnvConfig.control_hz"):
        EnvConfig(control_hz=0.0)
    with pytest.raises(ValueError, match="EnvConfig.duration_s"):
        EnvConfig(duration_s=0.1)


MARGIN = 0.05
"""The trained policy's mean max impulse on the fixed falls must be at least 5% below the untrained policy's."""


def test_tiny_ppo_run_lowers_the_impulse_and_its_export_matches(env, tmp_path):
    """Brax's PPO on the quick preset (CPU): the exported deterministic policy lowers the mean max impulse of the
    training falls by ``MARGIN`` against the untrained policy, run through the full-body controller of eval.py; the
    numpy export equals Brax's deterministic policy and the JAX controller's forward pass."""
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.rl import controller, ppo
    from fallmace.rl.training import EXPORT, export, initial_params, run_ppo

    cfg = dataclasses.replace(QUICK, progress=False)
    summary = run_ppo(cfg, tmp_path)
    assert summary["env_steps"] == cfg.num_timesteps
    trained = controller.load_inputs(tmp_path / EXPORT, env.scene)
    export(tmp_path / "initial.npz", env, initial_params(env, cfg))
    untrained = controller.load_inputs(tmp_path / "initial.npz", env.scene)

    # Eight fixed falls of the training distribution (other draws than the training's own starts).
    keys = jax.random.split(jax.random.PRNGKey(123), 8)
    starts = jax.vmap(lambda k: jax.tree.map(lambda x: x[0], falls.random_starts(env.scene, k, 1, cfg.env.random)))(keys)
    sims = jax.vmap(lambda s: falls.pushed_sim(env.scene, s, cfg.env.random.push_s_max))(starts)
    before, _ = controller.joint_policy_falls(env.scene, sims, untrained, duration_s=cfg.env.duration_s)
    after, _ = controller.joint_policy_falls(env.scene, sims, trained, duration_s=cfg.env.duration_s)
    b, a = float(np.mean(before.max_window_impulse)), float(np.mean(after.max_window_impulse))
    print(f"tiny PPO run: mean max impulse {b:.4f} -> {a:.4f} N s ({100 * (a / b - 1):+.1f}%)")
    assert a <= (1 - MARGIN) * b, (b, a)

    # Export parity: numpy against Brax's own deterministic policy and against the JAX controller.
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    params = initial_params(env, cfg)
    nets = ppo.network_factory(cfg)(env.observation_size, env.action_size,
                                    preprocess_observations_fn=running_statistics.normalize)
    brax_policy = ppo_networks.make_inference_fn(nets)(params, deterministic=True)
    obs = jax.random.normal(jax.random.PRNGKey(0), (16, env.observation_size))
    ref = np.asarray(brax_policy(obs, jax.random.PRNGKey(1))[0])
    numpy_policy = JointPolicy.load(tmp_path / "initial.npz")
    np.testing.assert_allclose(numpy_policy.action(np.asarray(obs)), ref, atol=1e-5)
    jax_action = np.asarray(jax.vmap(lambda o: controller.action(untrained, o))(obs))
    np.testing.assert_allclose(jax_action, ref, atol=1e-5)
