"""The joint-space fall environment and its policy export: reset/step, the reward's telescoping, pushes in any
direction, the numpy export's parity with Brax's policy and the JAX controller, and the eval controller against the
environment."""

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


def test_push_direction_turns_the_push_about_the_vertical(scene):
    """0 rad pushes along the robot's forward axis, +pi/2 to its left (up x forward); the wrench is that force."""
    from mujoco import mjx

    from fallmace.body.scene import push_direction, push_wrench

    fw, up = np.asarray(scene.forward), np.asarray(scene.up)
    np.testing.assert_allclose(np.asarray(push_direction(scene, 0.0)), fw, atol=1e-7)
    np.testing.assert_allclose(np.asarray(push_direction(scene, np.pi / 2)), np.cross(up, fw), atol=1e-7)
    np.testing.assert_allclose(np.asarray(push_direction(scene, np.pi)), -fw, atol=1e-6)
    d = mjx.kinematics(scene.mjx_model, mjx.make_data(scene.mjx_model).replace(qpos=jnp.asarray(scene.stance_qpos[0])))
    w = np.asarray(push_wrench(scene, d, 3.0, direction=push_direction(scene, 1.0)))
    np.testing.assert_allclose(w[scene.push_body, :3], 3.0 * np.asarray(push_direction(scene, 1.0)), atol=1e-6)
    assert np.count_nonzero(np.abs(w).sum(1)) == 1  # on the push body alone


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


def _brax_params(env, cfg, seed=0):
    """Brax's PPO networks at ``cfg``'s sizes with fresh parameters, the normaliser fed observations so that its mean
    and std are not trivial: (Brax's ppo.networks module, networks, (normaliser, policy, value))."""
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    from fallmace.rl import ppo

    norm, policy, value = ppo.init_params(env, cfg, jax.random.PRNGKey(seed))
    seen = jax.random.normal(jax.random.PRNGKey(seed + 1), (64, env.observation_size)) * 2.0 + 0.5
    return ppo_networks, ppo.make_networks(env, cfg), (running_statistics.update(norm, seen), policy, value)


def test_export_matches_braxs_deterministic_policy_and_the_jax_controller(env, tmp_path):
    """The numpy export (``deploy.joint_policy``) and the JAX controller's forward pass equal Brax's deterministic
    policy (tanh of the Gaussian's mean after the observation normaliser) on random observations."""
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.rl import controller
    from fallmace.rl.training import export

    ppo_networks, nets, params = _brax_params(env, QUICK)
    export(tmp_path / "p.npz", env, params)
    brax_policy = ppo_networks.make_inference_fn(nets)(params, deterministic=True)
    obs = jax.random.normal(jax.random.PRNGKey(5), (16, env.observation_size)) * 3.0
    ref = np.asarray(brax_policy(obs, jax.random.PRNGKey(1))[0])
    assert np.abs(ref).max() > 0.05  # a real, non-degenerate action
    numpy_policy = JointPolicy.load(tmp_path / "p.npz")
    np.testing.assert_allclose(numpy_policy.action(np.asarray(obs)), ref, atol=1e-5)
    inputs = controller.load_inputs(tmp_path / "p.npz", env.scene)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda o: controller.action(inputs, o))(obs)), ref, atol=1e-5)
    with pytest.raises(ValueError, match="finite"):
        numpy_policy.action(np.full(env.observation_size, np.nan))
    (tmp_path / "bad.npz").write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="unreadable or corrupt"):
        JointPolicy.load(tmp_path / "bad.npz")


def test_checkpoints_round_trip_and_refuse_corrupt_or_foreign_ones(env, tmp_path):
    from fallmace.rl import ppo
    from fallmace.rl.training import CHECKPOINT, identity, load_checkpoint, save_checkpoint

    _, _, params = _brax_params(env, QUICK, seed=3)
    ident = identity(QUICK)
    save_checkpoint(tmp_path, 4096, params, ident)
    template = ppo.init_params(env, QUICK, jax.random.PRNGKey(0))
    step, back = load_checkpoint(tmp_path, template, ident)
    assert step == 4096
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    import dataclasses

    with pytest.raises(ValueError, match="another configuration"):
        load_checkpoint(tmp_path, template, identity(dataclasses.replace(QUICK, learning_rate=0.5)))
    (tmp_path / CHECKPOINT).write_bytes((tmp_path / CHECKPOINT).read_bytes()[:100])
    with pytest.raises(ValueError, match="unreadable or corrupt"):
        load_checkpoint(tmp_path, template, ident)
    assert not list(tmp_path.glob("*.tmp"))


def test_train_ppo_cli_refuses_bad_values_and_a_resume_without_checkpoint(tmp_path, capsys):
    import train_ppo

    for flags, message in ((["--num-envs", "0"], "PPOConfig.num_envs must be an integer"),
                           (["--num-envs", "48"], "must be a multiple of num_envs"),
                           (["--env.control-hz", "0"], "EnvConfig.control_hz must be in")):
        with pytest.raises(SystemExit):
            train_ppo.parse_cli(["--preset", "quick", *flags])
        captured = capsys.readouterr()
        assert message in " ".join((captured.out + captured.err).replace("│", " ").split()), flags
    cfg, resume = train_ppo.parse_cli(["--preset", "quick", "--resume", str(tmp_path)])
    assert resume == str(tmp_path) and cfg.num_envs == QUICK.num_envs
    with pytest.raises(SystemExit, match="config.json"):
        train_ppo.main(cfg, resume=str(tmp_path))


def test_env_steps_without_nan_its_return_is_minus_the_max_impulse_and_eval_replays_it(env, tmp_path):
    """One batch of four falls, reset and run for a whole episode (12 control steps of 40 physics steps), jitted and
    vmapped: two under uniformly random actions, two under a (randomly initialised) exported policy. Observations stay
    finite; each return equals minus the meter's max 20 ms impulse; and eval.py's full-body controller
    (``rl.controller``) on the same starts with the same policy gives the same falls, so that what PPO optimises is
    what eval.py measures."""
    from fallmace.rl import controller
    from fallmace.rl.training import export

    _, _, params = _brax_params(env, QUICK, seed=2)
    export(tmp_path / "p.npz", env, params)
    inputs = controller.load_inputs(tmp_path / "p.npz", env.scene)
    policy = jnp.asarray([False, False, True, True])

    @jax.jit
    def episode(keys, key):
        states = jax.vmap(env.reset)(keys)

        def body(carry, k):
            st = carry
            noise = jax.random.uniform(k, (4, env.action_size), minval=-1.0, maxval=1.0)
            act = jnp.where(policy[:, None], jax.vmap(lambda o: controller.action(inputs, o))(st.obs), noise)
            st = jax.vmap(env.step)(st, act)
            return st, (st.reward, jnp.isfinite(st.obs).all())

        end, (rewards, finite) = jax.lax.scan(body, states, jax.random.split(key, env.episode_steps))
        return states, end, rewards, finite

    start, end, rewards, finite = episode(jax.random.split(jax.random.PRNGKey(9), 4), jax.random.PRNGKey(4))
    assert start.obs.shape == (4, env.observation_size)
    assert bool(np.all(np.asarray(finite)))
    assert np.all(np.asarray(end.done) == 1.0)  # the time limit (or the fall settled)
    returns = -np.asarray(rewards).sum(0)
    max_window = np.asarray(end.pipeline_state.meter.max_window)
    np.testing.assert_allclose(returns, max_window, rtol=1e-5, atol=1e-6)
    assert np.all(max_window > 0.1)  # they fell: a real impulse, not an empty meter
    np.testing.assert_allclose(np.asarray(start.pipeline_state.push_dir), np.broadcast_to(env.scene.forward, (4, 3)),
                               atol=1e-7)  # the quick preset pushes forward

    sims = jax.tree.map(lambda x: x[2:], start.pipeline_state)
    end_s = float(sims.data.time[0]) + env.episode_steps * env.substeps * env.scene.dt  # where the episode's steps end
    ref, _ = controller.joint_policy_falls(env.scene, sims, inputs, duration_s=end_s)
    np.testing.assert_allclose(max_window[2:], np.asarray(ref.max_window_impulse), rtol=2e-3, atol=2e-3)
