"""The joint-space fall environment and its policy export: reset/step, the reward's telescoping, pushes in any
direction, the numpy export's parity with Brax's policy and the JAX controller, and the eval controller against the
environment."""

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiers import slow_fixture

from fallmace.body import falls
from fallmace.rl.config import PPO_PRESETS, EnvConfig

QUICK = PPO_PRESETS["quick"][1]
TINY = dataclasses.replace(QUICK, trainer="jax", num_envs=16, batch_size=16, num_minibatches=4, unroll_length=5,
                           num_eval_envs=16, num_timesteps=2 * 320, num_evals=2)
"""The CPU test setting of the own PPO: 16 falls of the quick preset's environment, 320 control steps per update."""

UNFILTERED = pathlib.Path(__file__).parent / "data" / "joint_policy_unfiltered.npz"
"""A BioloidGP joint-policy export trained on 1.5 s falls without a target filter (tests/data/README.md)."""


@pytest.fixture(scope="module")
def scene():
    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    return make_scene(load_robot("bioloidgp"))


@pytest.fixture(scope="module")
def env(scene):
    from fallmace.rl.env import FallEnv

    return FallEnv(scene, QUICK.env)


@slow_fixture(scope="module")
def tiny_trainer(env):
    """``jaxppo.Trainer`` at ``TINY``: its jitted reset, rollout and update, compiled once for the module's tests."""
    from fallmace.rl import jaxppo

    return jaxppo.Trainer(env, TINY)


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


@pytest.mark.slow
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


def test_brax_parameters_round_trip_through_the_one_checkpoint_format(env, tmp_path):
    """Brax's PPO parameters (normaliser, policy, value) are a pytree like every trainer's state: they round-trip
    through ``infra.checkpoint`` (the lifecycle's refusals are tests/test_lifecycle.py's)."""
    from fallmace.infra.checkpoint import load_checkpoint, save_checkpoint
    from fallmace.rl import ppo
    from fallmace.rl.training import PPO_RUN

    _, _, params = _brax_params(env, QUICK, seed=3)
    ident = PPO_RUN.identity(QUICK)
    save_checkpoint(tmp_path / "c.npz", params, ident, 3, {"step": 4096})
    template = ppo.init_params(env, QUICK, jax.random.PRNGKey(0))
    back, counter, extra = load_checkpoint(tmp_path / "c.npz", template, ident)
    assert counter == 3 and extra == {"step": 4096}
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_ppo_cli_refuses_bad_values_by_name(capsys):
    from fallmace.apps import train_ppo

    for flags, message in ((["--num-envs", "0"], "PPOConfig.num_envs must be an integer"),
                           (["--num-envs", "48"], "must be a multiple of num_envs"),
                           (["--env.control-hz", "0"], "EnvConfig.control_hz must be in")):
        with pytest.raises(SystemExit):
            train_ppo.parse_cli(["--preset", "quick", *flags])
        captured = capsys.readouterr()
        assert message in " ".join((captured.out + captured.err).replace("│", " ").split()), flags


def _first_episode(traj, n_steps):
    """(returns (N,), ended (N,)) of each environment's first episode in a ``collect`` trajectory."""
    from fallmace.rl.jaxppo import first_episode

    rewards, dones = np.asarray(traj[3])[:n_steps], np.asarray(traj[4])[:n_steps]
    return (rewards * first_episode(dones)).sum(0), dones.any(0)


def test_env_steps_without_nan_its_return_is_minus_the_max_impulse_and_eval_replays_it(env, tiny_trainer, tmp_path):
    """A batch of 16 falls reset and run for a whole episode (12 control steps of 40 physics steps) by the trainer's
    jitted functions: under sampled (random) actions the observations and rewards stay finite and every fall ends;
    under a randomly initialised policy's deterministic action, each return equals minus the max 20 ms impulse
    that eval.py's full-body controller (``rl.controller``, from the exported policy, on the same starts) measures,
    so that what PPO optimises is what eval.py reports."""
    from fallmace.rl import controller, jaxppo
    from fallmace.rl.training import export

    tr = tiny_trainer
    starts = tr.reset(jax.random.split(jax.random.PRNGKey(9), TINY.num_envs))
    assert starts.obs.shape == (16, env.observation_size)
    np.testing.assert_allclose(np.asarray(starts.pipeline_state.push_dir), np.broadcast_to(env.scene.forward, (16, 3)),
                               atol=1e-7)  # the quick preset pushes forward
    ts = jaxppo.init_state(env, TINY, jax.random.PRNGKey(2))
    _, traj = tr.collect(ts, starts, starts, jax.random.PRNGKey(4), 1.0)
    assert all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(traj))
    returns, ended = _first_episode(traj, env.episode_steps)
    assert np.all(ended) and np.all(returns < -0.1)  # every fall ended (the time limit, or settled) with a real impulse

    _, traj = tr.collect(ts, starts, starts, jax.random.PRNGKey(4), 0.0)
    returns, ended = _first_episode(traj, env.episode_steps)
    assert np.all(ended)
    export(tmp_path / "p.npz", env, jaxppo.export_params(ts))
    inputs = controller.load_inputs(tmp_path / "p.npz", env.scene)
    sims = jax.tree.map(lambda x: x[:4], starts.pipeline_state)
    end_s = float(sims.data.time[0]) + env.episode_steps * env.substeps * env.scene.dt  # where the episode's steps end
    ref, _ = controller.joint_policy_falls(env.scene, sims, inputs, duration_s=end_s)
    np.testing.assert_allclose(-returns[:4], np.asarray(ref.max_window_impulse), rtol=2e-3, atol=2e-3)


# --- fallmace.rl.jaxppo: the project's own PPO -------------------------------------------------------------------------


def test_gae_equals_a_plain_loop():
    """Generalised advantage estimation (``jaxppo.gae``) against the textbook backward loop, with episode ends."""
    from fallmace.rl.jaxppo import gae

    rng = np.random.default_rng(0)
    t, n, gamma, lam = 7, 3, 0.9, 0.8
    r, v, last = rng.normal(size=(t, n)), rng.normal(size=(t, n)), rng.normal(size=n)
    d = (rng.random((t, n)) < 0.3).astype(np.float32)
    adv, target = gae(jnp.asarray(r), jnp.asarray(d), jnp.asarray(v), jnp.asarray(last), gamma, lam)
    ref = np.zeros((t, n))
    for j in range(n):
        running, next_v = 0.0, last[j]
        for i in reversed(range(t)):
            delta = r[i, j] + gamma * next_v * (1 - d[i, j]) - v[i, j]
            running = delta + gamma * lam * (1 - d[i, j]) * running
            ref[i, j], next_v = running, v[i, j]
    np.testing.assert_allclose(np.asarray(adv), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(target), ref + v, rtol=1e-5, atol=1e-6)


def test_normalizer_is_the_mean_and_std_of_everything_seen():
    from fallmace.rl.jaxppo import STD_MIN, normalizer_init, normalizer_update

    rng = np.random.default_rng(1)
    batches = [rng.normal(3.0, 2.0, size=(k, 4, 5)) for k in (1, 6, 3)]
    batches[1][..., 4] = 7.0  # a constant entry: its std is floored
    n = normalizer_init(5)
    for b in batches:
        n = normalizer_update(n, jnp.asarray(b, jnp.float32))
    seen = np.concatenate([b.reshape(-1, 5) for b in batches])
    np.testing.assert_allclose(np.asarray(n.mean), seen.mean(0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(n.std), np.maximum(seen.std(0), STD_MIN), rtol=1e-4)
    assert float(n.count) == len(seen)


def test_jaxppo_export_matches_its_deterministic_policy_and_checkpoints_round_trip(env, tmp_path):
    """The numpy export and the eval controller give the trainer's deterministic action (tanh of the Gaussian's
    mean after the clipped normaliser), here on observations far outside the normaliser's spread; the whole
    training state round-trips through a checkpoint."""
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.infra.checkpoint import load_checkpoint, save_checkpoint
    from fallmace.rl import controller, jaxppo
    from fallmace.rl.training import PPO_RUN, export

    cfg = dataclasses.replace(QUICK, trainer="jax")
    ts = jaxppo.init_state(env, cfg, jax.random.PRNGKey(3))
    seen = jax.random.normal(jax.random.PRNGKey(4), (64, env.observation_size)) * 0.5 + 0.2
    ts = ts.replace(normalizer=jaxppo.normalizer_update(ts.normalizer, seen))
    export(tmp_path / "p.npz", env, jaxppo.export_params(ts))
    obs = jax.random.normal(jax.random.PRNGKey(5), (16, env.observation_size)) * 8.0  # beyond OBS_CLIP sigmas
    policy_net, _ = jaxppo._networks(cfg, env.action_size)
    loc, _ = jaxppo.gaussian(policy_net, ts.policy, jaxppo.normalize(ts.normalizer, obs))
    ref = np.tanh(np.asarray(loc))
    assert np.abs(ref).max() > 0.05
    np.testing.assert_allclose(JointPolicy.load(tmp_path / "p.npz").action(np.asarray(obs)), ref, atol=1e-5)
    inputs = controller.load_inputs(tmp_path / "p.npz", env.scene)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda o: controller.action(inputs, o))(obs)), ref, atol=1e-5)

    save_checkpoint(tmp_path / "c.npz", ts, PPO_RUN.identity(cfg), 1)
    back, counter, _ = load_checkpoint(tmp_path / "c.npz", jaxppo.init_state(env, cfg, jax.random.PRNGKey(0)),
                                       PPO_RUN.identity(cfg))
    assert counter == 1
    for a, b in zip(jax.tree.leaves(ts), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_tiny_ppo_run_lowers_the_max_impulse_of_its_falls(env, tiny_trainer):
    """Ten PPO updates (3,200 control steps) on 16 fixed falls lower their mean max impulse under the deterministic
    policy by at least 5% from the freshly initialised policy's (measured 0.811 -> 0.72-0.74 N s with the output
    layer as initialised; it now starts near Unplanned, ``policy_init_scale``)."""
    from fallmace.rl import jaxppo

    tr = tiny_trainer
    starts = tr.eval_starts()
    ts0 = jaxppo.init_state(env, TINY, jax.random.PRNGKey(0))
    before = tr.evaluate(ts0, starts)
    ts, mean_return = tr.run_updates(ts0, 10, pool=starts)
    after = tr.evaluate(ts, starts)
    assert int(ts.step) == 10 * tr.steps_per_update == 3200
    assert np.isfinite(mean_return) and mean_return < 0
    assert before["episode_max_impulse"] > 0.3  # real falls
    np.testing.assert_allclose(before["episode_reward"], -before["episode_max_impulse"], rtol=1e-5)
    assert after["episode_max_impulse"] <= 0.95 * before["episode_max_impulse"], (before, after)


def test_a_tiny_ppo_run_writes_its_rows_export_and_summary(tmp_path, tiny_trainer):
    """``run_ppo`` at TINY (two updates, an evaluation after each; the module's compiled trainer): row 0 is the
    starting policy with Unplanned on the same falls, then one row per evaluation; the export loads (its resume and
    refusals: tests/test_lifecycle.py)."""
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.infra.run import RunDirectory
    from fallmace.rl.training import EXPORT, METRICS, PPO_RUN, run_ppo

    with RunDirectory(PPO_RUN, tmp_path / "r", TINY, resume=False) as run:
        summary = run_ppo(TINY, run, trainer=tiny_trainer)
    rows = [json.loads(line) for line in (tmp_path / "r" / METRICS).read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 320, 640] and [r["iteration"] for r in rows] == [0, 1, 2]
    assert rows[0]["unplanned_episode_max_impulse"] > 0.3  # the same falls with the start pose held, for reference
    assert summary["env_steps"] == 640 and summary["trainer"] == "jax"
    assert summary["unplanned_eval_mean_max_impulse"] == rows[0]["unplanned_episode_max_impulse"]
    JointPolicy.load(tmp_path / "r" / EXPORT)


def test_batched_steps_in_chunks_what_vmap_steps_at_once():
    """``jaxppo.batched`` (the CPU's chunked stepping) equals ``vmap`` for batches below, at and above the chunk,
    divisible by it or not."""
    from fallmace.rl.jaxppo import batched

    def f(a, tree):
        return a * 2.0 + tree["b"].sum(), {"c": tree["b"] - a[0]}

    for n in (3, 8, 16, 24, 30):
        a = jnp.arange(n * 3.0).reshape(n, 3)
        tree = {"b": jnp.linspace(0.0, 1.0, n * 4).reshape(n, 4)}
        got, ref = jax.jit(batched(f, 8))(a, tree), jax.vmap(f)(a, tree)
        for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_shipped_joint_policies_fit_their_robot_and_eval_finds_them(scene, tmp_path):
    """``--joint-policy robot`` / ``robot:any``: the robot folder's PPO exports load for its scene (refused if for
    another robot or actuator set), act within [-1, 1] at 50 Hz and run with their guards (onset, target filter,
    hold from the export's horizon) as eval.py's defaults say; a folder without them is refused by name."""
    import types

    from fallmace.config import EvalConfig
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.evaluation.controllers import SHIPPED_JOINT, Subject, load_joint_policy
    from fallmace.evaluation.full_body_report import guard_settings, guard_text
    from fallmace.evaluation.report import guards_of

    fake = Subject(spec=scene.spec, scene=scene, kin=None, gravity=9.8, robot="bioloidgp")
    defaults = {f.name: f.default for f in dataclasses.fields(EvalConfig)
                if f.name.startswith("joint_") and f.name != "joint_policy"}  # the guards' defaults

    def joint_policy(subject, config):
        return load_joint_policy(config.joint_policy, subject, guards_of(config)).inputs

    # Both were trained on 4 s falls under a 0.15 s target filter (docs/rl.md, "The shipped policies"); a policy
    # trained without one (tests/data) takes the guard filter once landed.
    expected = {"robot": (4.0, "from its first query, and held from 4 s."),
                "robot:any": (4.0, "from its first query, and held from 4 s.")}
    assert set(expected) == set(SHIPPED_JOINT)
    for name, file in SHIPPED_JOINT.items():
        inputs = joint_policy(fake, types.SimpleNamespace(**defaults, joint_policy=name))
        hold, text = expected[name]
        assert inputs.hold_after_s == hold and inputs.onset_tilt == pytest.approx(np.radians(5.0))
        assert guard_text(guard_settings(inputs)).endswith("tilted 5° from its stance, its targets are low-passed "
                                                           f"(0.15 s) {text}")
        assert inputs.substeps == 20 and inputs.action_size == scene.mj_model.nu
        policy = JointPolicy.load(scene.spec.folder / file)
        a = policy.action(np.zeros(policy.observation_size))
        assert a.shape == (scene.mj_model.nu,) and np.all(np.abs(a) <= 1.0)
    bare = joint_policy(fake, types.SimpleNamespace(**defaults | {"joint_guards": False}, joint_policy="robot"))
    assert guard_text(guard_settings(bare)) == ("PPO (joint space) ran as trained, without its guards "
                                                "(--no-joint-guards), with the target filter it was trained under "
                                                "(0.15 s) from its first query.")
    elsewhere = dataclasses.replace(fake, spec=types.SimpleNamespace(folder=tmp_path))
    with pytest.raises(ValueError, match="ships no joint_policy.npz"):
        joint_policy(elsewhere, types.SimpleNamespace(**defaults, joint_policy="robot"))


@pytest.mark.slow
def test_the_head_contact_and_pitch_costs_telescope_to_the_head_window_and_the_pitch_past_the_limit(scene):
    """With ``head_contact_weight`` w, ``head_touch_penalty`` h, ``pitch_weight`` v and ``tilt_weight`` u, a fall's
    return is minus (its max 20 ms impulse + w x the head part's largest window + h if the head part touched + v x
    its torso's largest pitch past ``pitch_limit`` + u x its largest tilt past ``tilt_limit``): 8 N pushes held to the end
    (zero actions: Unplanned) of 1.5 s falls at 25 Hz, where the head lands and the torso pitches past the limit.
    A run that leaves w and v at 0 keeps the checkpoint identity it had before the fields existed."""
    from fallmace.config import FallCostConfig, RandomFallsConfig
    from fallmace.rl.config import PPOConfig
    from fallmace.rl.env import FallEnv
    from fallmace.rl.training import PPO_RUN

    identity = PPO_RUN.identity
    limit = 2.55  # rad: some of these falls' torsos pitch past it (2.7-2.8 on MuJoCo's physics), some not (2.4-2.5)
    cfg = EnvConfig(control_hz=25.0, duration_s=1.5, cost=FallCostConfig(head_contact_weight=2.0, head_touch_penalty=0.7,
                                                                          pitch_limit=limit, pitch_weight=1.5,
                                                                          tilt_limit=limit, tilt_weight=0.5),
                    random=RandomFallsConfig(push_min=8.0, push_max=8.0))
    env = FallEnv(scene, cfg)
    head = scene.spec.part_index("head")

    def step(state, _):
        nxt = env.step(state, jnp.zeros(env.action_size))
        return nxt, nxt.reward * (1.0 - state.done)  # nothing counts once the fall has settled

    def fall(key):
        start = env.reset(key)
        state, rewards = jax.lax.scan(step, start, None, length=env.episode_steps)
        meter, sim = state.pipeline_state.meter, state.pipeline_state
        return (rewards.sum(), meter.max_window, meter.max_part_window[head], start.pipeline_state.max_pitch,
                sim.max_pitch, sim.max_tilt, jnp.isfinite(sim.first_touch[head]))

    returns, window, head_window, pitch0, pitch, tilt, touched = map(
        np.asarray, jax.jit(jax.vmap(fall))(jax.random.split(jax.random.PRNGKey(3), 6)))
    assert head_window.max() > 0.2  # some of these falls land the head (Unplanned's one-foot falls do)
    assert pitch.max() > limit + 0.1 and (pitch < limit).any() and pitch0.max() < limit  # past the limit, and not
    assert touched.any()  # the touch penalty charges these falls (once each: the sum below)
    np.testing.assert_allclose(-returns, window + 2.0 * head_window + 0.7 * touched
                               + 1.5 * np.maximum(pitch - limit, 0.0) + 0.5 * np.maximum(tilt - limit, 0.0),
                               rtol=1e-4, atol=1e-5)
    assert tilt.max() > limit + 0.1  # the tilt cost charges too (forward falls: tilt and pitch nearly equal)
    for field in ("head_contact_weight", "head_touch_penalty", "pitch_weight", "pitch_limit"):
        with pytest.raises(ValueError, match=f"FallCostConfig.{field} must be in"):
            FallCostConfig(**{field: -1.0})
        assert field not in identity(PPOConfig())["env"]["cost"]
    assert identity(PPOConfig(env=cfg))["env"]["cost"]["head_contact_weight"] == 2.0
    assert identity(PPOConfig(env=cfg))["env"]["cost"]["pitch_weight"] == 1.5


@pytest.mark.slow
def test_the_guards_hold_the_stance_through_a_small_push_filter_the_targets_and_freeze_past_the_horizon(scene):
    """The shipped any-direction policy under its guards (``rl.controller``), two-feet falls pushed 1 N and 5 N, run in
    three spans of 0.2 s with the hold at 0.45 s (queries at 0.1 + k 0.02 s): the 1 N push, which the robot stands
    through (its torso tilts under 5 degrees), leaves the start targets untouched, where the unguarded policy moves
    them; the 5 N fall's policy acts, its targets do not change after 0.45 s, and once it has landed on its hands
    the sent targets approach them as the filter says: by exp(-0.2 / 0.15) over the last span. Until a landing part
    is the current contact the policy's targets are sent as they are; with the filter from the onset, they are
    filtered from the first query on (the same compiled rollout)."""
    from fallmace.body import rollout
    from fallmace.rl import controller

    sims, _ = falls.push_starts(scene, falls.starts(scene, np.zeros(2, np.int32), np.asarray([1.0, 5.0])), 0.1)
    path = UNFILTERED  # trained without a target filter: the guard filter is its
    guarded = controller.load_inputs(path, scene, guards=True).replace(hold_after_s=0.45)
    assert controller.load_inputs(path, scene, guards=True).hold_after_s == 1.5  # the export's training horizon
    assert guarded.filter_tau == 0.15 and not guarded.filter_from_onset
    assert guarded.landing_parts == tuple(scene.spec.part_index(p) for p in ("knees", "elbows", "hands", "head"))
    from_onset = controller.load_inputs(path, scene, guards=True, filter_from="onset").replace(hold_after_s=0.45)
    assert from_onset.filter_from_onset
    with pytest.raises(ValueError, match="filter_from"):
        controller.load_inputs(path, scene, guards=True, filter_from="impact")
    bare = controller.load_inputs(path, scene)
    assert bare.onset_tilt == 0.0 and bare.hold_after_s == float("inf") and bare.filter_tau == 0.0
    run = jax.jit(jax.vmap(lambda s, c, i: rollout.simulate(scene, controller.joint_policy_control, s, c, 200,
                                                            inputs=i)[:2], in_axes=(0, 0, None)))
    s1, c1 = run(sims, controller.initial_states(sims), guarded)
    s2, c2 = run(s1, c1, guarded)
    _, c3 = run(s2, c2, guarded)
    _, c_bare = run(sims, controller.initial_states(sims), bare)
    _, c_onset = run(sims, controller.initial_states(sims), from_onset)  # the same compiled rollout
    ctrl0 = np.asarray(sims.ctrl0)
    assert not bool(c3.active[0]) and np.array_equal(np.asarray(c3.sent[0]), ctrl0[0])  # 1 N: stance held
    assert np.abs(np.asarray(c_bare.sent[0]) - ctrl0[0]).max() > 0.05  # unguarded, the policy moves at 1 N
    assert bool(c1.active[1]) and np.abs(np.asarray(c1.targets[1]) - ctrl0[1]).max() > 0.05  # 5 N: it acts
    np.testing.assert_array_equal(np.asarray(c3.targets[1]), np.asarray(c2.targets[1]))  # frozen from 0.45 s
    # Filtered once landed: the controller sees the contact before its step, so a landing in the span's last step
    # is filtered from the next one on.
    assert not bool(c1.filtering[1]) or int(s1.contact[1]) in guarded.landing_parts
    if not bool(c1.filtering[1]):
        np.testing.assert_array_equal(np.asarray(c1.sent[1]), np.asarray(c1.targets[1]))
    assert bool(c2.filtering[1]) and int(s2.contact[1]) in guarded.landing_parts
    assert bool(c_onset.filtering[1]) and not bool(c_onset.filtering[0])  # from the first query; 1 N: no query
    assert np.abs(np.asarray(c_onset.sent[1] - c_onset.targets[1])).max() > 1e-3
    gap2, gap3 = (np.abs(np.asarray(c.sent[1] - c.targets[1])).max() for c in (c2, c3))
    assert gap2 > 1e-3
    np.testing.assert_allclose(gap3 / gap2, np.exp(-0.2 / 0.15), rtol=2e-3)


def test_the_numpy_guarded_policy_holds_the_stance_then_queries_at_its_rate_then_freezes():
    """``GuardedJointPolicy`` without its filter: start targets while the IMU's gravity is within 5 degrees of the
    stance's, the policy's targets once tilted past it (kept until control_dt has passed), the last ones from the
    horizon on; with it, the sent targets approach the policy's by 1 - exp(-dt / tau) per call, from the first
    query on (the default) or once the observation's contact is a landing part; a bad start_gravity, onset, time
    constant or start of the filter is refused by name."""
    from fallmace.deploy.joint_policy import GuardedJointPolicy, InputError, JointPolicy

    policy = JointPolicy.load(UNFILTERED)
    n, rng = policy.action_size, np.random.default_rng(0)
    start = rng.uniform(-0.3, 0.3, n)
    guarded = GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0], filter_tau=0.0)
    assert guarded.hold_after_s == policy.horizon_s == 1.5

    def obs(tilt_deg):
        o = rng.normal(0.0, 0.3, policy.observation_size)
        a = np.radians(tilt_deg)
        o[2 * n: 2 * n + 3] = [np.sin(a), 0.0, -np.cos(a)]
        return o

    np.testing.assert_array_equal(guarded.targets(obs(3.0), 0.10), start)  # standing: the stance held
    tilted = obs(8.0)
    first = guarded.targets(tilted, 0.12)
    np.testing.assert_allclose(first, policy.targets(tilted, start))
    np.testing.assert_array_equal(guarded.targets(obs(2.0), 0.13), first)  # within control_dt: held; still active
    second = guarded.targets(obs(2.0), 0.12 + policy.control_dt)
    assert not np.array_equal(second, first)  # queried again though upright now: the onset is passed once
    np.testing.assert_array_equal(guarded.targets(obs(40.0), 1.6), second)  # past the horizon: frozen
    with pytest.raises(InputError, match="start_gravity"):
        GuardedJointPolicy(policy, start, [0.0, 0.0, 0.0])
    with pytest.raises(InputError, match="onset_tilt"):
        GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0], onset_tilt=-0.1)
    with pytest.raises(InputError, match="filter_tau"):
        GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0], filter_tau=-1.0)
    with pytest.raises(InputError, match="filter_from"):
        GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0], filter_from="impact")

    onset = GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0], filter_from="onset")  # from the first query
    assert onset.filter_tau == 0.15
    np.testing.assert_array_equal(onset.targets(obs(3.0), 0.10), start)
    tilted = obs(8.0)
    a = 1.0 - np.exp(-0.02 / 0.15)
    np.testing.assert_allclose(onset.targets(tilted, 0.12), start + a * (policy.targets(tilted, start) - start))
    # A first call already past the onset: the filter starts from the start targets (no time has passed), as the
    # JAX controller's does from the first step, instead of sending the policy's first targets unfiltered.
    late = GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0], filter_from="onset")
    np.testing.assert_allclose(late.targets(tilted, 0.10), start)
    b = 1.0 - np.exp(-0.001 / 0.15)
    np.testing.assert_allclose(late.targets(tilted, 0.101), start + b * (policy.targets(tilted, start) - start))

    filtered = GuardedJointPolicy(policy, start, [0.0, 0.0, -1.0])  # the default: filtered once landed, 0.15 s
    assert filtered.filter_tau == 0.15 and filtered.filter_from == "landing"
    hands = policy.contact_slice.start + policy.landing_parts[2]
    o1 = obs(20.0)
    o1[policy.contact_slice] = 0.0
    first = filtered.targets(o1, 0.2)  # not landed: the policy's targets as they are
    np.testing.assert_allclose(first, policy.targets(o1, start))
    o2 = obs(30.0)
    o2[policy.contact_slice] = 0.0
    o2[hands] = 1.0
    sent = filtered.targets(o2, 0.2 + policy.control_dt)  # landed on the hands: filtered toward the new targets
    a = 1.0 - np.exp(-policy.control_dt / 0.15)
    np.testing.assert_allclose(sent, first + a * (policy.targets(o2, start) - first))


@pytest.mark.slow
def test_a_policy_trained_under_a_target_filter_runs_with_it_and_eval_replays_its_return(scene, tmp_path):
    """``EnvConfig.filter_tau``: the servos get the policy's targets low-passed at every physics step from the first
    control step on. Its export records the filter, and the eval controller runs it from the first query with or
    without guards (whatever the guard filter's settings say): four falls of 0.6 s at 25 Hz under a strongly acting
    random policy return minus the max impulse that the controller measures on the same starts, and the same
    controller without the filter measures other falls."""
    from fallmace.deploy.joint_policy import GuardedJointPolicy, JointPolicy
    from fallmace.rl import controller, jaxppo
    from fallmace.rl.env import FallEnv
    from fallmace.rl.training import export

    env = FallEnv(scene, dataclasses.replace(QUICK.env, filter_tau=0.1))
    ts = jaxppo.init_state(env, dataclasses.replace(QUICK, policy_init_scale=1.0), jax.random.PRNGKey(2))
    export(tmp_path / "p.npz", env, jaxppo.export_params(ts))
    inputs = controller.load_inputs(tmp_path / "p.npz", scene)
    assert inputs.filter_tau == 0.1 and inputs.filter_from_onset and inputs.onset_tilt == 0.0
    guarded = controller.load_inputs(tmp_path / "p.npz", scene, guards=True, filter_tau=0.3, filter_from="landing")
    assert guarded.filter_tau == 0.1 and guarded.filter_from_onset and guarded.hold_after_s == 0.6
    numpy_guarded = GuardedJointPolicy(JointPolicy.load(tmp_path / "p.npz"), np.zeros(env.action_size),
                                       [0.0, 0.0, -1.0], filter_from="landing")
    assert numpy_guarded.filter_tau == 0.1 and numpy_guarded.filter_from == "onset"

    def step(state, _):
        nxt = env.step(state, controller.action(inputs, state.obs))
        return nxt, nxt.reward * (1.0 - state.done)  # nothing counts once the fall has settled

    starts = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(6), 4))
    _, rewards = jax.jit(jax.vmap(lambda s: jax.lax.scan(step, s, None, length=env.episode_steps)))(starts)
    end_s = float(starts.pipeline_state.data.time[0]) + env.episode_steps * env.substeps * scene.dt
    filtered, _ = controller.joint_policy_falls(scene, starts.pipeline_state, inputs, duration_s=end_s)
    unfiltered, _ = controller.joint_policy_falls(scene, starts.pipeline_state, inputs.replace(filter_tau=0.0),
                                                  duration_s=end_s)
    returns = np.asarray(rewards).sum(1)
    assert np.all(returns < -0.1)
    np.testing.assert_allclose(-returns, np.asarray(filtered.max_window_impulse), rtol=2e-3, atol=2e-3)
    assert np.abs(np.asarray(unfiltered.max_window_impulse) - np.asarray(filtered.max_window_impulse)).max() > 0.01


def test_init_from_starts_a_run_from_another_runs_networks_and_refuses_a_mismatch(env, tmp_path):
    """``PPOConfig.init_from``: the policy, value and normaliser of the named run's checkpoint, a fresh optimiser at
    step 0 (the run then evaluates before training, as a fresh one); refused for another network size, a missing
    checkpoint or the brax trainer; not part of a checkpoint's identity (a resume ignores it)."""
    from fallmace.infra.checkpoint import save_checkpoint
    from fallmace.rl import jaxppo
    from fallmace.rl.config import PPOConfig
    from fallmace.rl.training import CHECKPOINT, PPO_RUN, initial_state

    identity = PPO_RUN.identity
    src = jaxppo.init_state(env, TINY, jax.random.PRNGKey(5))
    src = src.replace(normalizer=jaxppo.normalizer_update(src.normalizer, jnp.ones((8, env.observation_size))),
                      step=jnp.int32(4096))
    save_checkpoint(tmp_path / CHECKPOINT, src, identity(TINY), 1)
    cfg = dataclasses.replace(TINY, init_from=str(tmp_path))
    ts = initial_state(env, cfg)
    for a, b in zip(jax.tree.leaves((src.policy, src.value, src.normalizer)),
                    jax.tree.leaves((ts.policy, ts.value, ts.normalizer))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fresh = jaxppo.init_state(env, TINY, jax.random.PRNGKey(TINY.seed))
    assert int(ts.step) == 0 and np.array_equal(np.asarray(ts.key), np.asarray(fresh.key))
    for a, b in zip(jax.tree.leaves(ts.opt_state), jax.tree.leaves(fresh.opt_state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="init_from"):
        initial_state(env, dataclasses.replace(cfg, policy_hidden=(16, 16)))
    with pytest.raises(ValueError, match="init_from"):
        initial_state(env, dataclasses.replace(cfg, init_from=str(tmp_path / "missing")))
    with pytest.raises(ValueError, match="init_from needs trainer 'jax'"):
        PPOConfig(trainer="brax", init_from=str(tmp_path))
    assert identity(cfg) == identity(TINY)


def test_init_from_an_export_takes_its_policy_and_normaliser_and_refuses_another_action_scale(env, scene, tmp_path):
    """``init_from`` a joint-policy export: its policy layers and normaliser (mean and std; the count
    ``EXPORT_NORMALIZER_COUNT``), a fresh value and optimiser, step 0; the deterministic actions equal the export's.
    An export of another action scale is refused by name."""
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.rl import jaxppo
    from fallmace.rl.env import FallEnv
    from fallmace.rl.training import EXPORT_NORMALIZER_COUNT, export, initial_state

    src = jaxppo.init_state(env, TINY, jax.random.PRNGKey(5))
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, env.observation_size))
    src = src.replace(normalizer=jaxppo.normalizer_update(src.normalizer, obs))
    export(tmp_path / "p.npz", env, jaxppo.export_params(src))
    cfg = dataclasses.replace(TINY, init_from=str(tmp_path / "p.npz"))
    ts = initial_state(env, cfg)
    fresh = jaxppo.init_state(env, TINY, jax.random.PRNGKey(TINY.seed))
    for a, b in zip(jax.tree.leaves((src.policy, src.normalizer.mean, src.normalizer.std)),
                    jax.tree.leaves((ts.policy, ts.normalizer.mean, ts.normalizer.std))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(jax.tree.leaves((fresh.value, fresh.opt_state, fresh.key)),
                    jax.tree.leaves((ts.value, ts.opt_state, ts.key))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(ts.step) == 0 and float(ts.normalizer.count) == EXPORT_NORMALIZER_COUNT
    np.testing.assert_allclose(ts.normalizer.summed_var / ts.normalizer.count, ts.normalizer.std**2, rtol=1e-6)
    loc, _ = jaxppo.gaussian(jaxppo._networks(TINY, env.action_size)[0], ts.policy, jaxppo.normalize(ts.normalizer, obs))
    np.testing.assert_allclose(np.tanh(np.asarray(loc)), JointPolicy.load(tmp_path / "p.npz").action(np.asarray(obs)),
                               atol=1e-5)
    other = FallEnv(scene, dataclasses.replace(QUICK.env, action_scale=0.5))
    with pytest.raises(ValueError, match="init_from .*action_scale is 1.0, this run's 0.5"):
        initial_state(other, cfg)


def test_value_warmup_holds_the_policy_then_restarts_the_optimiser(env, tiny_trainer):
    """``value_warmup_steps`` 320 (one TINY update): the first update changes the value alone (the policy and the
    normaliser are held) and ends with a fresh
    optimiser state; the next one trains the policy. (The module's trainer, its config changed in that field only:
    the warm-up is decided outside the compiled update.)"""
    import copy

    from fallmace.rl import jaxppo

    tr = copy.copy(tiny_trainer)
    tr.cfg = dataclasses.replace(TINY, value_warmup_steps=tr.steps_per_update)
    starts = tr.eval_starts()
    ts0 = jaxppo.init_state(env, TINY, jax.random.PRNGKey(0))
    ts1, _ = tr.run_updates(ts0, 1, pool=starts)
    for a, b in zip(jax.tree.leaves((ts0.policy, ts0.normalizer)), jax.tree.leaves((ts1.policy, ts1.normalizer))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(ts0.value), jax.tree.leaves(ts1.value)))
    for a, b in zip(jax.tree.leaves(ts1.opt_state), jax.tree.leaves(tr.opt.init((ts1.policy, ts1.value)))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    ts2, _ = tr.run_updates(ts1, 1, pool=starts)
    for before, after in ((ts1.policy, ts2.policy), (ts1.normalizer, ts2.normalizer)):
        assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))
    with pytest.raises(ValueError, match="value_warmup_steps needs trainer 'jax'"):
        dataclasses.replace(TINY, trainer="brax", value_warmup_steps=320)


class _ReachEnv:
    """A toy environment with ``FallEnv``'s interface and no physics engine: a point in the plane moves 0.2 x the
    action per step; the reward is minus its distance to (0.5, -0.3); an episode is 8 steps. PPO's own gradient steps
    are tested on it in the fast tier, where compiling MJX's step is too slow."""

    observation_size, action_size, episode_steps = 2, 2, 8
    goal = jnp.asarray([0.5, -0.3])

    def reset(self, rng):
        from fallmace.rl.env import State

        x = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        return State(pipeline_state=jnp.zeros((), jnp.int32), obs=x, reward=jnp.zeros(()), done=jnp.zeros(()),
                     metrics={"distance": jnp.zeros(())})

    def step(self, state, action):
        x = state.obs + 0.2 * action
        t = state.pipeline_state + 1
        d = jnp.linalg.norm(x - self.goal)
        return state.replace(pipeline_state=t, obs=x, reward=-d, done=(t >= self.episode_steps).astype(jnp.float32),
                             metrics={"distance": d})


def test_ppo_gradient_steps_teach_a_toy_reaching_task():
    """``jaxppo.Trainer``'s rollouts, advantages and clipped-surrogate updates (the code that trains the fall policy)
    on ``_ReachEnv``: 40 updates of 16 environments raise the deterministic policy's return on its fixed evaluation
    starts by more than half the gap between the initial policy (which holds still) and a bound on the best it could
    do (measured: -8.76 -> -2.57 against a bound of -1.81, 89% of the gap)."""
    from fallmace.rl import jaxppo

    cfg = dataclasses.replace(TINY, num_timesteps=40 * 320, learning_rate=3e-3, num_updates_per_batch=4,
                              entropy_cost=0.0, reward_scaling=1.0, discounting=0.9)
    env = _ReachEnv()
    tr = jaxppo.Trainer(env, cfg)
    starts = tr.eval_starts()
    ts0 = jaxppo.init_state(env, cfg, jax.random.PRNGKey(0))
    before = tr.evaluate(ts0, starts)["episode_reward"]
    ts, mean_return = tr.run_updates(ts0, 40, pool=starts)
    after = tr.evaluate(ts, starts)["episode_reward"]
    # The best return: full speed toward the goal, then stay on it.
    d0 = np.linalg.norm(np.asarray(starts.obs) - np.asarray(env.goal), axis=1)
    steps = np.arange(1, env.episode_steps + 1)[:, None]
    best = -np.maximum(d0[None] - 0.2 * np.sqrt(2) * steps, 0.0).sum(0).mean()  # |a_i| <= 1 per axis
    assert int(ts.step) == 40 * tr.steps_per_update and np.isfinite(mean_return)
    assert after - before > 0.5 * (best - before), (before, after, best)
