"""The MACE network, selection, the learner's targets and rules, and the numpy deployment export."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.config import LearnerConfig
from fallmace.infra import sharding
from fallmace.learning import learner, mace
from fallmace.model.abstract import action_box
from fallmace.model.initial import make_start_distribution, sample_initial_states


@pytest.fixture(scope="module")
def net(model, spec):
    return mace.make_mace(model, spec.n_experts)


@pytest.fixture(scope="module")
def params(net):
    return net.init(jax.random.key(0))


def random_states(spec, n, seed=0):
    s, _ = sample_initial_states(make_start_distribution(spec), jax.random.key(seed), (n,))
    k = jax.random.split(jax.random.key(seed + 1), 3)
    # Any contact, not only the stances' pivots, and a spread of rates.
    return s.replace(c1=jax.random.randint(k[0], (n,), 0, len(spec.parts)),
                     dtheta1=jax.random.uniform(k[1], (n,), minval=0.1, maxval=8.0),
                     dr1=jax.random.uniform(k[2], (n,), minval=-0.1, maxval=0.1))


def test_shapes_and_parameter_count(net, params, spec, model):
    s = random_states(spec, 7)
    assert mace.values(net, params["critic"], s).shape == (7, 8)
    acts = mace.actions(net, model, params["actor"], s)
    assert acts.shape == (7, 8, 3)
    # 13 inputs (one-hot of 9 parts + 4), dense layers with biases: 1056 d + 1032 a + 273960.
    assert mace.parameter_count(params) == 1056 * 13 + 1032 * 3 + 273_960 == 290_784
    lo, hi = action_box(model, s.c1[:, None], jnp.arange(8))
    assert bool(jnp.all((acts >= lo - 1e-6) & (acts <= hi + 1e-6)))  # inside each expert's box


def test_masking_never_chooses_a_non_successor(net, params, spec, model):
    s = random_states(spec, 500, seed=3)
    succ = np.asarray(spec.successors)
    act = jax.jit(mace.act, static_argnums=(0, 6))
    for key in (None, jax.random.key(1)):
        part, _, _ = act(net, model, params, s, key, 5.0, 0.2)
        part, c1 = np.asarray(part), np.asarray(s.c1)
        has = succ[c1, : spec.n_experts].any(1)
        assert (part[~has] == -1).all()
        assert succ[c1[has], part[has]].all()


def test_boltzmann_probabilities_by_hand():
    v = jnp.array([0.2, 0.5, 0.9, 0.1])
    mask = jnp.array([True, True, False, True])
    p = np.asarray(mace.boltzmann_probabilities(v, mask, 0.5))
    e = np.exp(np.array([0.2, 0.5, 0.1]) / 0.5)
    np.testing.assert_allclose(p, [e[0] / e.sum(), e[1] / e.sum(), 0.0, e[2] / e.sum()], rtol=1e-6)
    # Sampling follows them.
    draws = jax.random.categorical(jax.random.key(0), jnp.log(jnp.maximum(jnp.asarray(p), 1e-30)), shape=(20000,))
    np.testing.assert_allclose(np.bincount(np.asarray(draws), minlength=4) / 20000, p, atol=0.015)


def test_temperature_schedule():
    c = LearnerConfig()
    assert float(learner.temperature(c, 0)) == pytest.approx(5.0)
    assert float(learner.temperature(c, 125)) == pytest.approx(2.5)
    assert float(learner.temperature(c, 250)) == pytest.approx(0.05)
    assert float(learner.temperature(c, 900)) == pytest.approx(0.05)


def test_critic_target_and_actor_rule_by_hand(net, params, spec, model):
    config = LearnerConfig()
    s = random_states(spec, 6, seed=5)
    nxt = random_states(spec, 6, seed=6)
    r = jnp.array([0.9, 0.3, 0.7, 0.5, 0.95, 0.6])
    done = jnp.array([False, False, True, False, False, False])
    y = np.asarray(learner.td_target(net, model, config, params["critic"], r, nxt, done))
    v_next = np.asarray(mace.values(net, params["critic"], nxt))
    succ = np.asarray(spec.successors)[np.asarray(nxt.c1), : spec.n_experts]
    for i in range(6):
        if bool(done[i]) or not succ[i].any():
            assert y[i] == pytest.approx(float(r[i]))
        else:
            assert y[i] == pytest.approx(min(float(r[i]), 0.9 * v_next[i][succ[i]].max()), rel=1e-6)
    # Positive TD: only tuples with y above the best successor value of s move their actor.
    c = jnp.array([spec.part_index(p) for p in ("hands", "head", "knees", "hands", "l_toe", "head")])
    a = jnp.asarray(np.random.default_rng(0).uniform([0.5, 0.05, -0.03], [2.5, 0.9, 0.03], (6, 3)), jnp.float32)
    loss, frac = learner.actor_loss(params["actor"], net, model, config, params, params["critic"], (s, a, c, r, nxt, done))
    v_s = np.asarray(mace.values(net, params["critic"], s))
    succ_s = np.asarray(spec.successors)[np.asarray(s.c1), : spec.n_experts]
    best = np.where(succ_s, v_s, -np.inf).max(1)
    positive = y > best
    raw = np.asarray(net.actors.apply({"params": params["actor"]}, net.features(s)))[np.arange(6), np.asarray(c)]
    lo, hi = (np.asarray(x) for x in action_box(model, s.c1, c))
    u_pred, u_taken = (np.tanh(raw) + 1) / 2, np.clip((np.asarray(a) - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
    per = 0.5 * ((u_pred - u_taken) ** 2).sum(1)
    expected = per[positive].sum() / max(positive.sum(), 1)
    assert float(loss) == pytest.approx(expected, rel=1e-5, abs=1e-8)
    assert float(frac) == pytest.approx(positive.mean())


def test_buffer_insert_wraps_and_drops_invalid():
    buf = learner.empty_buffer(5)
    z = jnp.zeros(4)
    s = learner.FallState(c1=jnp.arange(4, dtype=jnp.int32), theta1=z, dtheta1=z, r1=z, dr1=z, t=z)
    valid = jnp.array([True, False, True, True])
    buf = learner.insert(buf, s, jnp.zeros((4, 3)), jnp.arange(4), jnp.arange(4.0), s, jnp.zeros(4, bool), valid)
    assert int(buf.size) == 3 and np.asarray(buf.reward)[:3].tolist() == [0.0, 2.0, 3.0]
    buf = learner.insert(buf, s, jnp.zeros((4, 3)), jnp.arange(4), jnp.arange(4.0) + 10, s, jnp.zeros(4, bool), jnp.ones(4, bool))
    assert int(buf.size) == 5 and int(buf.ptr) == 2
    assert np.asarray(buf.reward).tolist() == [12.0, 13.0, 3.0, 10.0, 11.0]


def test_export_parity_and_numpy_only(net, params, spec, model, tmp_path):
    """The numpy policy equals the JAX one: the network's choices and actions exactly (< 1e-5); after the
    action filter too, but for the rare state where a candidate sits within float32 rounding of a table
    cell's edge (float64 in numpy), at most 1 in 200 here."""
    from fallmace.config import ActionFilterConfig
    from fallmace.deploy.policy import Policy
    from fallmace.learning.checkpoint import export_policy

    path = tmp_path / "policy.npz"
    export_policy(path, jax.tree.map(np.asarray, params), spec, model, net)
    policy = Policy.load(path)
    s = random_states(spec, 400, seed=11)
    s = s.replace(t=jax.random.uniform(jax.random.key(12), s.t.shape, maxval=0.4))
    n = jax.tree.map(np.asarray, s)
    args = (n.c1, n.theta1, n.dtheta1, n.r1, n.dr1, n.t)
    raw_net = mace.make_mace(model, spec.n_experts, ActionFilterConfig(window=0.0, fallback=False, refine_window=0.0))
    part, raw_action, _ = mace.act(raw_net, model, params, s)
    np_part, np_raw = policy(*args, apply_filter=False)
    np.testing.assert_array_equal(np_part, np.asarray(part))
    going = np_part >= 0
    np.testing.assert_allclose(np_raw[going], np.asarray(raw_action.as_array())[going], atol=1e-5)

    part_f, action, _ = jax.jit(lambda p, s: mace.act(net, model, p, s))(params, s)
    np_part_f, np_action = policy(*args)
    np.testing.assert_array_equal(np_part_f, np.asarray(part_f))
    repaired = np.abs(np.asarray(action.as_array()) - np.asarray(raw_action.as_array())).max(-1) > 1e-6
    assert repaired[going].mean() > 0.02  # the filter acted on some states
    differ = np.abs(np_action - np.asarray(action.as_array())).max(-1) > 1e-5
    assert differ[going].mean() <= 0.005

    one_part, one_action = policy(int(s.c1[0]), float(s.theta1[0]), float(s.dtheta1[0]), float(s.r1[0]), float(s.dr1[0]),
                                  float(s.t[0]))
    assert int(one_part) == int(part[0]) and one_action.shape == (3,)
    code = (f"import sys; from fallmace.deploy.policy import Policy; Policy.load({str(path)!r})(0, 0.1, 2.0, 0.19); "
            "assert 'jax' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_actor_gain_reaches_the_box_faces_in_jax_and_numpy(params, spec, model, tmp_path):
    """``LearnerConfig.actor_gain`` g > 1: the squash reaches the box's faces at finite outputs (the plain tanh's
    g = 1 never does), the numpy policy's raw actions equal the JAX network's with the gain, an export records it
    and a run whose config says another gain refuses it; a gain outside [1, 2] is refused by name."""
    import dataclasses
    import types

    from fallmace.config import ActionFilterConfig, TrainConfig
    from fallmace.deploy.policy import Policy
    from fallmace.experiment import load_policy
    from fallmace.learning.checkpoint import export_policy, load_exported_params

    raw = jnp.asarray([-4.0, -2.0, 0.0, 2.0, 4.0])
    plain = mace.make_mace(model, spec.n_experts)
    gained = mace.make_mace(model, spec.n_experts, ActionFilterConfig(window=0.0, fallback=False, refine_window=0.0),
                            actor_gain=1.15)
    u1, u2 = np.asarray(mace.unit_action(plain, raw)), np.asarray(mace.unit_action(gained, raw))
    assert 0.0 < u1.min() and u1.max() < 1.0 and u1[2] == 0.5
    assert u2[0] == 0.0 and u2[-1] == 1.0 and u2[2] == 0.5
    path = tmp_path / "policy.npz"
    export_policy(path, jax.tree.map(np.asarray, params), spec, model, gained)
    assert load_exported_params(path)[1]["actor_gain"] == 1.15
    policy = Policy.load(path)
    s = random_states(spec, 200, seed=21)
    n = jax.tree.map(np.asarray, s)
    part, action, _ = mace.act(gained, model, params, s)
    np_part, np_action = policy(n.c1, n.theta1, n.dtheta1, n.r1, n.dr1, n.t, apply_filter=False)
    np.testing.assert_array_equal(np_part, np.asarray(part))
    going = np_part >= 0
    np.testing.assert_allclose(np_action[going], np.asarray(action.as_array())[going], atol=1e-5)
    filt = ActionFilterConfig(window=0.0, fallback=False, refine_window=0.0)
    same = TrainConfig(action_filter=filt, learner=dataclasses.replace(LearnerConfig(), actor_gain=1.15))
    load_policy(path, types.SimpleNamespace(spec=spec, config=same))
    plain_gain = TrainConfig(action_filter=filt, learner=dataclasses.replace(LearnerConfig(), actor_gain=1.0))
    with pytest.raises(ValueError, match="exported with actor gain 1.15"):
        load_policy(path, types.SimpleNamespace(spec=spec, config=plain_gain))
    with pytest.raises(ValueError, match="LearnerConfig.actor_gain must be in"):
        LearnerConfig(actor_gain=0.5)


def test_the_fallback_never_keeps_a_torso_impact_that_another_expert_avoids(net, params, spec, model):
    """At a greedy query the choice whose filtered action ends on the torso (infeasible, or lying flat before it
    lands) gives way to the best-valued successor whose action does not; checked by brute force over every expert
    on 400 random states of an untrained network (which chooses badly often)."""
    import dataclasses

    from fallmace.learning.action_filter import filter_action
    from fallmace.model.abstract import Action, phase

    s = random_states(spec, 400, seed=21)
    net = net.replace(action_filter=dataclasses.replace(net.action_filter, refine_window=0.0))  # the fallback alone
    plain = net.replace(action_filter=dataclasses.replace(net.action_filter, fallback=False))
    outcome = jax.jit(lambda p, x: mace.act(net, model, p, x)[:2])
    outcome_plain = jax.jit(lambda p, x: mace.act(plain, model, p, x)[:2])
    part, action = outcome(params, s)
    part0, action0 = outcome_plain(params, s)

    def torso(c2, a):
        _, tr = phase(model, s, jnp.maximum(c2, 0), a)
        return np.asarray(~tr.feasible | tr.failed) & (np.asarray(c2) >= 0)

    bad, bad0 = torso(part, action), torso(part0, action0)
    # Brute force: which states have some successor whose filtered action is safe?
    v = np.asarray(mace.masked_values(model, net, params["critic"], s))
    acts = mace.actions(net, model, params["actor"], s)
    any_safe = np.zeros(len(bad), bool)
    best_safe = np.full(len(bad), -1)
    for e in range(net.n_experts):
        c2 = jnp.full(s.c1.shape, e, jnp.int32)
        a, _ = filter_action(model, net.action_filter, s, c2, Action.from_array(acts[:, e]))
        ok = ~torso(c2, a) & np.isfinite(v[:, e])
        better = ok & ((best_safe < 0) | (v[:, e] > v[np.arange(len(v)), np.maximum(best_safe, 0)]))
        best_safe = np.where(better, e, best_safe)
        any_safe |= ok
    assert bad0.sum() > 10, "the untrained network must choose torso impacts for the test to mean anything"
    assert not np.any(bad & any_safe), "a torso impact was kept where another expert avoids it"
    np.testing.assert_array_equal(np.asarray(part)[any_safe], best_safe[any_safe])
    np.testing.assert_array_equal(np.asarray(part)[~bad0], np.asarray(part0)[~bad0])  # a safe choice is kept
    assert bad.sum() < bad0.sum()


@pytest.mark.slow
def test_the_rescue_finds_a_safe_action_where_no_expert_has_one(net, params, spec, model, tmp_path):
    """Where no successor's filtered action is safe, the rescue searches every successor's whole box: its choice is
    safe wherever some candidate of the grid is, and it is the candidate of the highest one-step value (brute force
    over the grid, expert by expert); the numpy policy makes the same choice on nearly all of those states."""
    import dataclasses

    from fallmace.deploy.policy import Policy
    from fallmace.learning.action_filter import box_grid
    from fallmace.learning.checkpoint import export_policy
    from fallmace.model.abstract import Action, phase, reward

    s = random_states(spec, 300, seed=31)
    s = s.replace(t=jax.random.uniform(jax.random.key(32), s.t.shape, maxval=0.4))
    net = net.replace(action_filter=dataclasses.replace(net.action_filter, refine_window=0.0))  # the rescue alone
    act = jax.jit(lambda p, x, rescue: mace.act(net, model, p, x, rescue=rescue)[:2], static_argnums=2)
    part, action = act(params, s, True)
    part0, action0 = act(params, s, False)

    def torso(c2, a):
        _, tr = phase(model, s, jnp.maximum(c2, 0), a)
        return np.asarray(~tr.feasible | tr.failed) & (np.asarray(c2) >= 0)

    stuck = torso(part0, action0)  # the fallback found no safe expert (or kept an unsafe greedy choice)
    best = np.full(len(stuck), -np.inf)
    for e in range(net.n_experts):  # brute force: the grid's best safe score, one expert at a time
        theta2, delta, rdot = box_grid(model, s.c1, jnp.int32(e))
        each = jax.tree.map(lambda x: x[:, None, None, None], s)
        nxt, tr = phase(model, each, jnp.int32(e), Action(theta2, delta, rdot))
        r = reward(tr.impulse)
        score = jnp.where(tr.done, r, jnp.minimum(r, jnp.max(mace.masked_values(model, net, params["critic"], nxt), -1)))
        ok = tr.feasible & ~tr.failed & mace.successor_mask(model, net, s.c1)[:, e, None, None, None]
        best = np.maximum(best, np.asarray(jnp.where(ok, score, -jnp.inf)).reshape(len(best), -1).max(-1))
    rescuable = stuck & np.isfinite(best)
    assert rescuable.sum() >= 20, "the untrained network must get stuck often for the test to mean anything"
    assert not np.any(torso(part, action) & rescuable), "a torso impact was kept where the rescue grid avoids it"
    # The rescue's choice has the grid's best score.
    nxt, tr = phase(model, s, jnp.maximum(part, 0), action)
    r = reward(tr.impulse)
    chosen = np.asarray(jnp.where(tr.done, r, jnp.minimum(r, jnp.max(mace.masked_values(model, net, params["critic"], nxt), -1))))
    np.testing.assert_allclose(chosen[rescuable], best[rescuable], rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(part)[~stuck], np.asarray(part0)[~stuck])  # a safe choice is kept

    path = tmp_path / "policy.npz"
    export_policy(path, jax.tree.map(np.asarray, params), spec, model, net)
    n = jax.tree.map(np.asarray, s)
    np_part, np_action = Policy.load(path)(n.c1, n.theta1, n.dtheta1, n.r1, n.dr1, n.t)
    same = (np_part == np.asarray(part)) & np.all(np.abs(np_action - np.asarray(action.as_array())) < 1e-4, -1)
    assert same[rescuable].mean() >= 0.97, same[rescuable].mean()  # float32 against float64 near ties may differ


def test_one_learning_update_fits_the_critic_and_moves_the_actor_toward_positive_td_actions(net, params, spec, model):
    """Algorithm 1's learning half (``learner.update``, one jitted call, no rollouts) on 64 hand-made terminal tuples
    (done, so the TD target is the reward itself): 300 critic steps cut the critic's squared error on them to under a
    fifth of the untrained network's (measured: 0.448 -> 0.013), and 300 actor steps bring the chosen experts' actions
    at least 15% closer to the taken ones on the tuples whose TD error is positive (measured: 24%, on 53 of the 64).
    A real gradient step of the trainer, without the rollouts' compile."""
    import dataclasses

    s = random_states(spec, 64, seed=11)
    succ = np.asarray(spec.successors)[np.asarray(s.c1), : spec.n_experts]
    rng = np.random.default_rng(2)
    c = jnp.asarray([rng.choice(np.flatnonzero(row)) if row.any() else 0 for row in succ], jnp.int32)
    lo, hi = (np.asarray(x) for x in action_box(model, s.c1, c))
    a = jnp.asarray(lo + rng.uniform(0.2, 0.8, lo.shape) * (hi - lo), jnp.float32)
    r = jnp.asarray(rng.uniform(0.3, 1.0, 64), jnp.float32)
    done = jnp.ones(64, bool)
    tuples = {"action": np.asarray(a), "part": np.asarray(c), "reward": np.asarray(r), "done": np.asarray(done)}
    for f in ("c1", "theta1", "dtheta1", "r1", "dr1", "t"):
        tuples[f"s_{f}"] = tuples[f"next_{f}"] = np.asarray(getattr(s, f))
    config = dataclasses.replace(LearnerConfig(), critic_updates=300, actor_updates=300, minibatch=32, buffer_size=64,
                                 learning_rate=1e-3)
    ts = learner.init_state(net, config, jax.random.key(3), tuples)
    batch = (s, a, c, r, s, done)
    err = lambda p: float(learner.critic_loss(p["critic"], net, model, config, ts.target_critic, batch))  # noqa: E731

    def actor_gap(p):
        raw = np.asarray(net.actors.apply({"params": p["actor"]}, net.features(s)))[np.arange(64), np.asarray(c)]
        pred = lo + (np.tanh(raw) + 1) / 2 * (hi - lo)
        return np.abs(pred - np.asarray(a)).sum(1)

    positive = np.asarray(r) > np.asarray(jnp.max(mace.masked_values(model, net, ts.params["critic"], s), -1))
    mesh = sharding.make_mesh()
    new, metrics = jax.jit(lambda ts, k1, k2: learner.update(net, model, config, mesh, ts, _no_transitions(s), k1, k2))(
        ts, jax.random.key(4), jax.random.key(5))
    assert int(new.iteration) == 1 and int(new.critic_steps) == 300 and int(new.buffer.size) == 64
    assert np.isfinite(float(metrics["critic_loss"])) and np.isfinite(float(metrics["actor_loss"]))
    assert err(new.params) < 0.2 * err(ts.params), (err(ts.params), err(new.params))
    assert positive.sum() >= 8  # the rule has tuples to learn from
    before, after = actor_gap(ts.params)[positive], actor_gap(new.params)[positive]
    assert after.mean() < 0.85 * before.mean(), (before.mean(), after.mean())


def _no_transitions(s):
    """A ``Transitions`` record of one contact for each state in ``s``, none of them valid (nothing joins the buffer)."""
    from fallmace.model.fall import Transitions

    one = jax.tree.map(lambda x: x[None], s)
    n = s.c1.shape[0]
    return Transitions(s=one, action=jnp.zeros((1, n, 3)), part=jnp.zeros((1, n), jnp.int32), reward=jnp.zeros((1, n)),
                       next=one, done=jnp.zeros((1, n), bool), valid=jnp.zeros((1, n), bool))
