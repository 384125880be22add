"""The safe-fall recipe's parts: the curriculum's progress and what it narrows, the observation noise, the tilt cost,
and the preset that puts them together (``rl.config.CurriculumConfig``, ``rl.env.FallEnv``)."""

import dataclasses

import jax
import numpy as np
import pytest

from fallmace.config import ROBUST_DYNAMICS, FallCostConfig, RandomFallsConfig
from fallmace.rl.config import PPO_PRESETS, CurriculumConfig, EnvConfig, PPOConfig


@pytest.fixture(scope="module")
def scene():
    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    return make_scene(load_robot("bioloidgp"))


def test_progress_rises_linearly_over_the_ramp_and_holds_at_one():
    cur = CurriculumConfig(ramp_fraction=0.25, push_start=0.5)
    assert cur.active and not CurriculumConfig().active
    assert not CurriculumConfig(ramp_fraction=0.5).active  # every range full from the start: nothing to widen
    assert [cur.progress(s, 1000) for s in (0, 125, 250, 900)] == [0.0, 0.5, 1.0, 1.0]
    assert CurriculumConfig().progress(0, 1000) == 1.0
    for field in ("ramp_fraction", "push_start", "dynamics_start", "cost_start"):
        with pytest.raises(ValueError, match=f"CurriculumConfig.{field} must be in"):
            CurriculumConfig(**{field: 1.5})
    with pytest.raises(ValueError, match="EnvConfig.obs_noise must be in"):
        EnvConfig(obs_noise=-0.1)
    with pytest.raises(ValueError, match="FallCostConfig.tilt_weight must be in"):
        FallCostConfig(tilt_weight=-1.0)


def test_runs_without_the_recipes_fields_keep_their_identity_and_the_preset_sets_them():
    """A run that leaves the noise, the curriculum and the tilt cost at their defaults has the identity it had before
    they existed; the safe-fall preset turns each on, with pushes from every direction on perturbed robots."""
    from fallmace.rl.training import PPO_RUN

    plain = PPO_RUN.identity(PPOConfig())
    assert "obs_noise" not in plain["env"] and "curriculum" not in plain["env"]
    assert "tilt_weight" not in plain["env"]["cost"] and "tilt_limit" not in plain["env"]["cost"]
    cfg = PPO_PRESETS["safe-fall"][1]
    recipe = PPO_RUN.identity(cfg)
    assert recipe["env"]["curriculum"]["ramp_fraction"] == 0.3 and recipe["env"]["obs_noise"] == 0.02
    assert recipe["env"]["cost"]["tilt_weight"] == 2.0
    assert cfg.env.random.push_angle_max == pytest.approx(np.pi) and cfg.env.dynamics == ROBUST_DYNAMICS
    assert cfg.robot == "bioloidgp" and dataclasses.replace(cfg, robot="op3").env == cfg.env  # any robot folder


@pytest.mark.slow
def test_the_curriculum_narrows_pushes_and_dynamics_and_scales_the_costs_and_the_filter(scene):
    """At p = 0 with every start fraction 0: every push is push_min (x push_scale), every fall's dynamics are the
    MJCF's, the cost factor 0, no target filter; at p = 1 the draws are those without a curriculum and the filter is
    ``filter_tau``; in between, the push range's top, each perturbed field's offset and the filter's time constant
    scale with the fraction."""
    from fallmace.body import falls
    from fallmace.rl.env import FallEnv

    cur = CurriculumConfig(ramp_fraction=0.5, push_start=0.0, dynamics_start=0.0, cost_start=0.0, filter_start=0.0)
    cfg = EnvConfig(random=RandomFallsConfig(push_angle_max=np.pi), dynamics=ROBUST_DYNAMICS, curriculum=cur,
                    filter_tau=0.15)
    env = FallEnv(scene, cfg, feet=np.arange(4))
    starts = falls.random_starts(scene, jax.random.PRNGKey(4), 8, cfg.random, None, cfg.dynamics)
    narrow = jax.jit(jax.vmap(env._curriculum, in_axes=(0, None)))
    m = scene.mj_model
    lo = cfg.random.push_min * scene.spec.push_scale
    s0, w0, tau0 = narrow(starts, 0.0)
    assert np.all(np.asarray(tau0) == 0)
    np.testing.assert_allclose(np.asarray(s0.push), lo, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s0.dyn.body_mass), np.broadcast_to(m.body_mass, (8, m.nbody)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(s0.dyn.mass), m.body_mass.sum(), rtol=1e-5)
    assert np.all(np.asarray(s0.dyn.delay) == 0) and np.all(np.asarray(w0) == 0)
    s1, w1, tau1 = narrow(starts, 1.0)
    np.testing.assert_allclose(np.asarray(tau1), 0.15, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(s1), jax.tree.leaves(starts)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    assert np.all(np.asarray(w1) == 1)
    sh, wh, tauh = narrow(starts, 0.5)
    np.testing.assert_allclose(np.asarray(tauh), 0.075, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sh.push) - lo, 0.5 * (np.asarray(starts.push) - lo), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(sh.dyn.dof_damping) - m.dof_damping,
                               0.5 * (np.asarray(starts.dyn.dof_damping) - m.dof_damping), rtol=1e-4, atol=1e-9)
    assert np.all(np.asarray(wh) == 0.5)
    # The filter's gain travels with the fall: 1 (targets as sent) at p = 0, the static filter's at p = 1.
    gain = jax.jit(lambda k, p: env.reset(k, p).info["alpha"])
    assert float(gain(jax.random.PRNGKey(0), 0.0)) == 1.0
    np.testing.assert_allclose(float(gain(jax.random.PRNGKey(0), 1.0)), 1.0 - np.exp(-scene.dt / 0.15), rtol=1e-5)


@pytest.mark.slow
def test_observation_noise_moves_the_sensed_entries_alone(scene):
    """``obs_noise`` adds noise of that std to the joint angles, velocities, gravity, gyro and accelerometer entries
    and leaves the contact flags, the time, the contact one-hot and the projected state as they are; each step draws
    anew (the info's key moves on)."""
    from fallmace.body import rollout
    from fallmace.rl.env import FallEnv, observe

    env = FallEnv(scene, EnvConfig(obs_noise=0.05), feet=np.arange(4))
    sim = jax.jit(lambda: rollout.reset(scene, 0, 2.0))()
    info = {"key": jax.random.PRNGKey(0)}
    noisy = jax.jit(lambda s, i: env._observe(s, i))
    obs1, info1 = noisy(sim, info)
    obs2, _ = noisy(sim, info1)
    clean = np.asarray(observe(scene, env.feet, sim))
    sensed = 2 * env.action_size + 9
    d1, d2 = np.asarray(obs1) - clean, np.asarray(obs2) - clean
    np.testing.assert_array_equal(d1[sensed:], 0.0)
    assert 0.02 < d1[:sensed].std() < 0.1 and not np.allclose(d1, d2)
    quiet, same = jax.jit(lambda s, i: FallEnv(scene, EnvConfig(), feet=env.feet)._observe(s, i))(sim, info)
    np.testing.assert_array_equal(np.asarray(quiet), clean)
    assert same is not None and np.array_equal(np.asarray(same["key"]), np.asarray(info["key"]))


def test_the_evaluation_policy_senses_through_its_own_noise_stream(scene):
    """``JointPolicyInputs.obs_noise`` (``fallmace eval --obs-noise``): 0 leaves the controller as it was (the
    noise key untouched); above 0 the policy's targets move, each fall of a batch with its own stream, the same
    on a rerun."""
    from fallmace.body import rollout
    from fallmace.rl import controller

    sim = jax.jit(lambda: rollout.reset(scene, 0, 2.0))()
    sims = jax.tree.map(lambda x: np.stack([x, x]), sim)  # two identical falls
    path = scene.spec.folder / "joint_policy_any.npz"
    quiet, noisy = (controller.load_inputs(path, scene, obs_noise=s) for s in (0.0, 0.05))
    assert noisy.obs_noise == 0.05 and quiet.obs_noise == 0.0
    start = controller.initial_states(sims)
    assert not np.array_equal(np.asarray(start.key[0]), np.asarray(start.key[1]))

    def step(inputs):
        return jax.jit(jax.vmap(lambda s, c: controller.joint_policy_control(scene, s, c, inputs)))(sims, start)

    (_, c0), (_, c1), (_, c2) = step(quiet), step(noisy), step(noisy)
    np.testing.assert_array_equal(np.asarray(c0.key), np.asarray(start.key))
    np.testing.assert_array_equal(np.asarray(c0.targets[0]), np.asarray(c0.targets[1]))
    assert np.abs(np.asarray(c1.targets - c0.targets)).max() > 1e-4
    assert not np.array_equal(np.asarray(c1.targets[0]), np.asarray(c1.targets[1]))
    np.testing.assert_array_equal(np.asarray(c1.targets), np.asarray(c2.targets))
    from fallmace.config import EvalConfig

    with pytest.raises(ValueError, match="EvalConfig.obs_noise must be in"):
        EvalConfig(run_dir="x", obs_noise=-0.1)
