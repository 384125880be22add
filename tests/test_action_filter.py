"""The policy's action filter: the candidate grid, its nearest feasible choice, and the numpy twin."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.config import ActionFilterConfig
from fallmace.learning.action_filter import candidates, offsets
from fallmace.learning.action_filter import filter_action as _filter_action
from fallmace.model.abstract import Action, FallState, action_box
from fallmace.model.abstract import phase as _phase

# Jitted once per shape: eager dispatch of the phases' scans would dominate the test time.
phase = jax.jit(_phase)
filter_action = jax.jit(_filter_action, static_argnums=(1,))

CONFIG = ActionFilterConfig(window=0.1, n_theta2=7, n_delta=5)


def edge_states(spec, model, n, seed):
    """Random states on random graph edges with random in-box actions: (state, c2, action)."""
    edges = np.argwhere(np.asarray(model.successors))
    rng = np.random.default_rng(seed)
    e = edges[rng.integers(0, len(edges), n)]
    s = FallState(c1=jnp.asarray(e[:, 0], jnp.int32), theta1=jnp.asarray(rng.uniform(-0.2, 0.6, n), jnp.float32),
                  dtheta1=jnp.asarray(rng.uniform(0.2, 4.0, n), jnp.float32),
                  r1=jnp.asarray(rng.uniform(0.08, 0.2, n), jnp.float32),
                  dr1=jnp.zeros(n, jnp.float32), t=jnp.asarray(rng.uniform(0.0, 0.4, n), jnp.float32))
    c2 = jnp.asarray(e[:, 1], jnp.int32)
    lo, hi = action_box(model, s.c1, c2)
    u = jnp.asarray(rng.uniform(0, 1, (n, 3)), jnp.float32)
    return s, c2, Action.from_array(lo + u * (hi - lo))


def test_grid_phase_equals_one_candidate_at_a_time(spec, model):
    """``phase`` on the broadcast candidate grid (one free phase per delta) equals it candidate by candidate."""
    s, c2, a = edge_states(spec, model, 6, seed=1)
    theta2, delta, _ = candidates(model, CONFIG, s.c1, c2, a)
    g = lambda x: x[..., None, None]  # noqa: E731
    nxt, tr = phase(model, jax.tree.map(g, s), g(c2), Action(theta2, delta, g(a.rdot)))
    shape = tr.feasible.shape
    full = lambda x: jnp.broadcast_to(x, shape).reshape(-1)  # noqa: E731
    flat_s = jax.tree.map(lambda x: full(g(x)), s)
    nxt1, tr1 = phase(model, flat_s, full(g(c2)), Action(full(theta2), full(delta), full(g(a.rdot))))
    np.testing.assert_array_equal(np.asarray(tr.reasons).reshape(-1), np.asarray(tr1.reasons))
    np.testing.assert_allclose(np.asarray(tr.impulse).reshape(-1), np.asarray(tr1.impulse), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(jnp.broadcast_to(nxt.theta1, shape)).reshape(-1), np.asarray(nxt1.theta1), atol=1e-6)


def test_filter_keeps_feasible_actions_and_picks_the_nearest_feasible(spec, model):
    s, c2, a = edge_states(spec, model, 400, seed=2)
    _, tr = phase(model, s, c2, a)
    fixed, found = filter_action(model, CONFIG, s, c2, a)
    feasible0 = np.asarray(tr.feasible)
    assert 0.05 < feasible0.mean() < 0.95  # the sample holds both kinds
    np.testing.assert_array_equal(np.asarray(fixed.as_array())[feasible0], np.asarray(a.as_array())[feasible0])
    _, tr_fixed = phase(model, s, c2, fixed)
    np.testing.assert_array_equal(np.asarray(tr_fixed.feasible), np.asarray(found))
    assert np.asarray(found)[~feasible0].mean() > 0.2  # it repairs a good share of the infeasible ones
    np.testing.assert_array_equal(np.asarray(fixed.rdot), np.asarray(a.rdot))
    # Brute force over the grid, candidate by candidate, for a few repaired cases.
    lo, hi = (np.asarray(x) for x in action_box(model, s.c1, c2))
    cases = np.flatnonzero(~feasible0 & np.asarray(found))[:5]
    grid = np.array([[tt, dt, 0.0] for dt in offsets(CONFIG.n_delta, CONFIG.window)
                     for tt in offsets(CONFIG.n_theta2, CONFIG.window)])
    a_np = np.asarray(a.as_array())
    cand = np.clip(a_np[cases, None] + grid * (hi - lo)[cases, None], lo[cases, None], hi[cases, None])  # (cases, grid, 3)
    rep = lambda x: jnp.repeat(jnp.asarray(x)[cases], len(grid))  # noqa: E731
    _, t1 = phase(model, jax.tree.map(rep, s), rep(c2), Action.from_array(jnp.asarray(cand.reshape(-1, 3), jnp.float32)))
    d = ((((cand - a_np[cases, None]) / (hi - lo)[cases, None])[..., :2]) ** 2).sum(-1)
    d = np.where(np.asarray(t1.feasible).reshape(d.shape), d, np.inf)
    np.testing.assert_allclose(np.asarray(fixed.as_array())[cases], cand[np.arange(len(cases)), d.argmin(1)], atol=1e-6)


def test_window_zero_is_no_filter(spec, model):
    s, c2, a = edge_states(spec, model, 50, seed=3)
    fixed, found = filter_action(model, ActionFilterConfig(window=0.0), s, c2, a)
    np.testing.assert_array_equal(np.asarray(fixed.as_array()), np.asarray(a.as_array()))
    np.testing.assert_array_equal(np.asarray(found), np.asarray(phase(model, s, c2, a)[1].feasible))


def test_numpy_feasibility_matches_the_model(spec, model, tmp_path):
    """The deployment's numpy feasibility test agrees with ``abstract.phase`` (float64 against float32:
    an action within rounding of a table cell's edge may differ, so a few per thousand are allowed)."""
    from fallmace.deploy.policy import Policy
    from fallmace.learning import mace
    from fallmace.learning.checkpoint import export_policy

    net = mace.make_mace(model, spec.n_experts)
    export_policy(tmp_path / "p.npz", jax.tree.map(np.asarray, net.init(jax.random.key(0))), spec, model, net)
    filt = Policy.load(tmp_path / "p.npz").filter
    s, c2, a = edge_states(spec, model, 2000, seed=4)
    _, tr = phase(model, s, c2, a)
    n = jax.tree.map(np.asarray, s)
    ok = filt.feasible(n.c1, n.theta1, n.dtheta1, n.r1, n.t, np.asarray(c2),
                       *(np.asarray(x, np.float64) for x in (a.theta2, a.delta, a.rdot)))
    assert 0.05 < ok.mean() < 0.95
    assert np.mean(ok != np.asarray(tr.feasible)) <= 0.003


@pytest.mark.parametrize("bad", [dict(window=-0.1), dict(window=1.5), dict(n_theta2=4), dict(n_delta=0)])
def test_bad_action_filter_config_is_refused(bad):
    field = next(iter(bad))
    with pytest.raises(ValueError, match=f"ActionFilterConfig.{field}"):
        ActionFilterConfig(**bad)
