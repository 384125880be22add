"""Per-fall perturbed dynamics (``body.dynamics``, ``DynamicsConfig``): the ranges drawn, the delay ring, a zero
perturbation that changes nothing, and perturbed MJX falls against CPU MuJoCo on the same perturbed model."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.body import dynamics, falls, reference
from fallmace.config import ROBUST_DYNAMICS, DynamicsConfig, RandomFallsConfig


@pytest.mark.parametrize("field,value", [("mass", 1.0), ("gain", -0.1), ("torso_com_m", 0.5), ("delay_s_max", 1.0),
                                         ("friction_max", 0.2)])
def test_dynamics_config_refuses_a_bad_value_by_name(field, value):
    base = {"friction_min": 0.5, "friction_max": 1.0}
    with pytest.raises(ValueError, match=f"DynamicsConfig.{field}"):
        DynamicsConfig(**(base | {field: value}))
    with pytest.raises(ValueError, match="friction_min"):
        DynamicsConfig(friction_max=1.0)
    assert not DynamicsConfig().active and ROBUST_DYNAMICS.active


def test_a_perturbation_stays_in_its_ranges(scene):
    m, cfg = scene.mj_model, ROBUST_DYNAMICS
    ctrl0 = jnp.asarray(scene.stance_ctrl[0], jnp.float32)
    p = jax.vmap(lambda k: dynamics.sample(scene, cfg, k, ctrl0))(jax.random.split(jax.random.PRNGKey(0), 256))
    ratio = np.asarray(p.body_mass)[:, 1:] / m.body_mass[1:]
    assert ratio.min() >= 1 - cfg.mass - 1e-6 and ratio.max() <= 1 + cfg.mass + 1e-6 and ratio.std() > 0.05
    np.testing.assert_allclose(np.asarray(p.body_inertia)[:, 1:] / m.body_inertia[1:], ratio[..., None] + 0 * m.body_inertia[1:],
                               rtol=1e-5)
    com = np.asarray(p.body_ipos) - m.body_ipos
    assert np.abs(com[:, scene.torso_body]).max() <= cfg.torso_com_m + 1e-7
    assert np.abs(np.delete(com, scene.torso_body, axis=1)).max() < 1e-6  # only the torso's COM moves
    mu = np.asarray(p.geom_friction)[:, :, 0]
    assert (mu == mu[:, :1]).all() and mu.min() >= 0.5 and mu.max() <= 1.2  # one coefficient per fall, every geom
    kp = np.asarray(p.actuator_gainprm)[:, :, 0] / m.actuator_gainprm[:, 0]
    np.testing.assert_allclose(np.asarray(p.actuator_biasprm)[:, :, 1] / m.actuator_biasprm[:, 1], kp, rtol=1e-5)
    assert kp.min() >= 0.75 - 1e-6 and kp.max() <= 1.25 + 1e-6
    np.testing.assert_allclose(np.asarray(p.mass), np.asarray(p.body_mass).sum(1), rtol=1e-6)
    d = np.asarray(p.delay)
    assert d.min() == 0 and d.max() == dynamics.delay_steps(cfg, scene.dt) == 20
    np.testing.assert_array_equal(np.asarray(p.sent)[0], np.broadcast_to(ctrl0, (21, len(ctrl0))))


def test_the_actuators_get_the_target_sent_delay_steps_ago(scene):
    cfg = DynamicsConfig(delay_s_max=0.003)
    p = dynamics.sample(scene, cfg, jax.random.PRNGKey(0), jnp.zeros(scene.mj_model.nu)).replace(delay=jnp.int32(2))
    got = []
    for t in range(1, 7):
        received, p = dynamics.send(p, jnp.full(scene.mj_model.nu, float(t)))
        got.append(float(received[0]))
    assert got == [0.0, 0.0, 1.0, 2.0, 3.0, 4.0]


def _falls(scene, dyn):
    cfg = RandomFallsConfig()
    start = falls.random_starts(scene, jax.random.PRNGKey(2018), 4, cfg, None, dyn)
    sims, _ = falls.push_starts(scene, start, cfg.push_s_max)
    return start, falls.unplanned_falls(scene, sims)[0]


@pytest.mark.slow
def test_an_unperturbed_perturbation_changes_no_fall(scene):
    """A perturbation at the MJCF's values (every range 0) gives the same falls as none."""
    cfg = RandomFallsConfig()
    start = falls.random_starts(scene, jax.random.PRNGKey(2018), 4, cfg)
    zero = jax.vmap(lambda k, c: dynamics.sample(scene, DynamicsConfig(), k, c))(jax.random.split(jax.random.PRNGKey(1), 4),
                                                                                 start.ctrl)
    plain = falls.unplanned_falls(scene, falls.push_starts(scene, start, cfg.push_s_max)[0])[0]
    same = falls.unplanned_falls(scene, falls.push_starts(scene, dataclasses.replace(start, dyn=zero), cfg.push_s_max)[0])[0]
    np.testing.assert_allclose(np.asarray(same.max_window_impulse), np.asarray(plain.max_window_impulse), rtol=1e-4)


@pytest.mark.slow
def test_perturbed_falls_are_cpu_mujocos_on_the_perturbed_model(scene):
    """Four randomised falls, each on its own perturbed robot: MJX's max impulse against CPU MuJoCo's on the same
    perturbed model (within 3%, as the unperturbed comparison), and the perturbations do change the falls."""
    start, perturbed = _falls(scene, ROBUST_DYNAMICS)
    _, nominal = _falls(scene, None)
    mjx_imp, nom = np.asarray(perturbed.max_window_impulse), np.asarray(nominal.max_window_impulse)
    assert np.abs(mjx_imp / nom - 1).max() > 0.02
    for i in range(4):
        one = jax.tree.map(lambda x: np.asarray(x)[i], start)
        ref = reference.cpu_fall(scene, int(one.stance), float(one.push), float(one.push_s), qpos=one.qpos, ctrl=one.ctrl,
                                 push_offset=one.push_offset, dyn=one.dyn)
        assert mjx_imp[i] == pytest.approx(ref["max_window_impulse"], rel=0.03), i


@pytest.mark.slow
def test_the_fall_environment_runs_on_perturbed_robots():
    """PPO's environment with ``EnvConfig.dynamics``: each episode its own robot, finite observations and rewards."""
    from fallmace.rl.config import PPO_PRESETS
    from fallmace.rl.training import make_env

    preset = PPO_PRESETS["quick"][1]
    cfg = dataclasses.replace(preset, env=dataclasses.replace(preset.env, dynamics=ROBUST_DYNAMICS))
    env = make_env(cfg)

    def episode(key):
        state = env.reset(key)
        for k in range(3):
            state = env.step(state, jax.random.uniform(jax.random.fold_in(key, k), (env.action_size,), minval=-1, maxval=1))
        return state

    state = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(0), 4))
    masses = np.asarray(state.pipeline_state.dyn.mass)
    assert np.isfinite(np.asarray(state.obs)).all() and np.isfinite(np.asarray(state.reward)).all()
    assert len(np.unique(masses)) == 4 and np.abs(masses / env.scene.mass - 1).max() < 0.15
