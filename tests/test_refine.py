"""The query's local refinement (``ActionFilterConfig.refine_window``): its choice against a brute-force search of
its grid, its invariants, and the numpy deployment twin against JAX."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.config import ActionFilterConfig
from fallmace.infra.export_format import offsets
from fallmace.learning import mace
from fallmace.model.abstract import Action, action_box, phase
from fallmace.model.initial import make_start_distribution, sample_initial_states

REFINE = ActionFilterConfig(refine_window=0.05, refine_n=5)


@pytest.fixture(scope="module")
def nets(model, spec):
    """(the refining network, the same without the refinement)."""
    return (mace.make_mace(model, spec.n_experts, REFINE),
            mace.make_mace(model, spec.n_experts, dataclasses.replace(REFINE, refine_window=0.0)))


@pytest.fixture(scope="module")
def params(nets):
    return nets[0].init(jax.random.key(3))


@pytest.fixture(scope="module")
def states(spec):
    s, _ = sample_initial_states(make_start_distribution(spec), jax.random.key(5), (300,))
    k = jax.random.split(jax.random.key(6), 3)
    return s.replace(c1=jax.random.randint(k[0], (300,), 0, len(spec.parts)),
                     dtheta1=jax.random.uniform(k[1], (300,), minval=0.2, maxval=6.0),
                     t=jax.random.uniform(k[2], (300,), maxval=0.4))


@pytest.fixture(scope="module")
def choices(nets, params, model, states):
    """(part, refined action, unrefined action) of the greedy query on ``states``, jitted."""
    net, plain = nets
    part, action, _ = jax.jit(lambda p, s: mace.act(net, model, p, s))(params, states)
    part0, action0, _ = jax.jit(lambda p, s: mace.act(plain, model, p, s))(params, states)
    np.testing.assert_array_equal(np.asarray(part), np.asarray(part0))  # the refinement never changes the part
    np.testing.assert_array_equal(np.asarray(action.rdot), np.asarray(action0.rdot))  # nor the rod speed
    return part, action, action0


def brute_force(score_one, net, model, s, part, action):
    """The refinement of one state by its definition: every grid candidate's one contact phase on its own
    (``score_one``: the contact's reward where the fall ends, else min(reward, the critics' best next value)), the
    best kept only where it beats the action itself."""
    cfg = net.action_filter
    off = jnp.asarray(offsets(cfg.refine_n, cfg.refine_window), jnp.float32)
    lo, hi = action_box(model, s.c1, part)
    span = jnp.maximum(hi - lo, 1e-12)  # float32, as the refinement's grid
    best, best_score, middle_score = None, -np.inf, None
    for i, od in enumerate(off):
        for j, ot in enumerate(off):
            t2 = jnp.clip(action.theta2 + ot * span[0], lo[0], hi[0])
            d = jnp.clip(action.delta + od * span[1], lo[1], hi[1])
            score = float(score_one(s, part, Action(t2, d, action.rdot)))
            if 2 * i + 1 == len(off) and 2 * j + 1 == len(off):
                middle_score = score
            if score > best_score:
                best, best_score = (float(t2), float(d)), score
    return best if best_score > middle_score else (float(action.theta2), float(action.delta))


def test_the_refined_action_is_the_grids_best(nets, params, model, states, choices):
    """On 12 states (8 it moved, 4 it kept) the refinement's action is the brute-force search's."""
    net, _ = nets
    part, action, action0 = choices
    score_one = jax.jit(lambda s, c2, a: mace.one_step_score(net, model, params["critic"], *phase(model, s, c2, a)))
    moved = np.nonzero(np.abs(np.asarray(action.as_array()) - np.asarray(action0.as_array())).max(-1) > 0)[0]
    assert len(moved) > 20  # random critics: the refinement acts on many states
    kept = [i for i in range(len(part)) if i not in set(moved.tolist()) and int(part[i]) >= 0]
    for i in list(moved[:8]) + kept[:4]:
        s = jax.tree.map(lambda x: x[i], states)
        want = brute_force(score_one, net, model, s, jnp.int32(part[i]), jax.tree.map(lambda x: x[i], action0))
        np.testing.assert_allclose([float(action.theta2[i]), float(action.delta[i])], want, atol=1e-6)


def test_the_refinement_never_lowers_the_score(nets, params, model, states, choices):
    """The refined action's one-step score is at least the unrefined one's, state by state."""
    net, _ = nets
    part, action, action0 = choices
    go = np.asarray(part) >= 0
    score = jax.jit(lambda a: mace.one_step_score(net, model, params["critic"], *phase(model, states, jnp.maximum(part, 0), a)))
    assert np.all(np.asarray(score(action))[go] >= np.asarray(score(action0))[go])


def test_numpy_refinement_matches_jax(nets, params, spec, model, states, choices, tmp_path):
    """The numpy refinement (``refine.Refinement``) refines JAX's unrefined choices as ``mace.refine`` does (float64
    against float32: near-ties may differ, at most 1 in 100 here); the numpy ``Policy``'s one-state path refines as
    its batch path; an export without the fields reads as no refinement."""
    from fallmace.deploy.policy import Policy
    from fallmace.infra.export_format import read_export
    from fallmace.learning.checkpoint import export_policy

    net, _ = nets
    path = tmp_path / "policy.npz"
    export_policy(path, jax.tree.map(np.asarray, params), spec, model, net)
    policy = Policy.load(path)
    part, _, action0 = choices
    refined = jax.jit(lambda p, s, c, a: mace.refine(net, model, p["critic"], s, c, a))(params, states, part, action0)
    n = jax.tree.map(np.asarray, states)
    np_refined = policy._refine(n.c1, n.theta1, n.dtheta1, n.r1, n.t, np.asarray(part),
                                np.asarray(action0.as_array(), np.float64))
    go = np.asarray(part) >= 0
    moved = np.abs(np.asarray(refined.as_array()) - np.asarray(action0.as_array())).max(-1) > 1e-6
    assert moved[go].mean() > 0.1  # random critics: the refinement acts on many states
    differ = np.abs(np_refined - np.asarray(refined.as_array())).max(-1) > 1e-5
    assert differ[go].mean() <= 0.01

    args = (n.c1, n.theta1, n.dtheta1, n.r1, n.dr1, n.t)
    np_part, np_action = policy(*args)
    for i in range(0, 300, 15):
        one_part, one_action = policy(*(a[i].item() for a in args))
        assert int(one_part) == int(np_part[i])
        np.testing.assert_allclose(one_action, np_action[i], atol=1e-12)
    meta = dict(policy.meta)
    meta["action_filter"] = {k: v for k, v in meta["action_filter"].items() if not k.startswith("refine")}
    old = Policy(read_export(path)[0], meta)
    assert old._refine is None
    _, unrefined = old(*args)
    assert np.any(np.abs(unrefined - np_action).max(-1) > 1e-6)  # the refinement is what differs
