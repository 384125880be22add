"""The DP planner against an independent numpy brute force, plan replay, grid nesting, 2015 behaviour."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.planning import dp
from fallmace.config import DPConfig, ModelConfig
from fallmace.model.initial import stance_state
from fallmace.planning.planner import experience, load_experience, load_planner, save_experience

COARSE = DPConfig(n_rdot=3, n_theta2=5, n_theta1=12, n_dtheta1=11, n_r1=4, batch=64, table_method="exact")
DT = 0.02  # a coarse integrator step keeps the brute force small


@pytest.fixture(scope="module")
def coarse_model(model):
    return model.replace(dt=DT, n_substeps=int(round(1.0 / DT)) + 1)


def graph(spec, edges):
    succ = np.zeros((len(spec.parts),) * 2, bool)
    for a, b in edges:
        succ[spec.part_index(a), spec.part_index(b)] = True
    return succ


# ----------------------------------------------------------------------------- the brute force (numpy, float64)


def np_free_fall_value(m, g, th, w, r):
    passes = (th >= 0) | (w**2 > 2 * g * (1 - np.cos(th)) / r)
    stopped = (w <= 0) | ~passes
    return np.where(stopped, 0.0, m * r * np.sqrt(np.maximum(w**2 + 2 * g * np.cos(th) / r, 0.0)))


def brute_force(model, succ, c1, th0, w0, r0, t0, n_rdot, n_theta2, next_value):
    """Every grid action from each state, simulated independently; returns (best value, best (theta2, delta, rdot))."""
    m, inertia, g = float(model.mass), float(model.inertia), float(model.gravity)
    occ, eidx = np.asarray(model.occupancy), np.asarray(model.edge_index)
    lo_t, hi_t = np.asarray(model.table_lo, float), np.asarray(model.table_hi, float)
    nr, nt = occ.shape[1], occ.shape[3]
    dt, n_delta = model.dt, model.n_substeps - 1
    th0, w0, r0 = map(np.atleast_1d, (th0, w0, r0))
    best = np_free_fall_value(m, g, th0, w0, r0)
    best_action = np.full((len(th0), 3), np.nan)
    rdots = np.linspace(-1, 1, n_rdot) * float(model.rdot_max)
    for ir, rdot in enumerate(rdots):
        th, w, r = th0.copy(), w0.copy(), r0.copy()
        alive = w0 > 0
        for k in range(1, n_delta + 1):
            y1a = rdot * np.cos(th) - r * np.sin(th) * w
            nth, nw, nrr = th + dt * w, w + dt * (g * np.sin(th) - 2 * rdot * w) / r, r + dt * rdot
            failed, stopped = np.abs(nth) > np.pi / 2, (np.abs(nth) <= np.pi / 2) & (nw <= 0)
            rod_ok = r0 + min(rdot, 0.0) * k * dt >= float(model.min_rod_length)
            act = alive & rod_ok
            frac = np.clip((np.pi / 2 - np.abs(th)) / np.maximum(np.abs(nth) - np.abs(th), 1e-12), 0, 1)
            y1b = rdot * np.cos(nth) - nrr * np.sin(nth) * nw
            j_cross = m * np.maximum(0, -(y1a + frac * (y1b - y1a)))
            for value, mask in ((0.0, act & stopped), (j_cross, act & failed)):
                better = mask & (value < best)
                best, best_action[better] = np.where(better, value, best), (np.nan, k * dt, rdot)
            land = act & ~failed & ~stopped
            for c2 in np.flatnonzero(succ[c1]):
                for theta2 in np.linspace(float(model.theta2_lo[c1, c2]), float(model.theta2_hi[c1, c2]), n_theta2):
                    phi = nth + theta2
                    with np.errstate(divide="ignore", invalid="ignore"):
                        r2 = nrr * np.cos(nth) / -np.cos(phi)
                    dx = r2 * np.sin(phi)
                    ydot2 = rdot * np.cos(nth) - nrr * np.sin(nth) * nw - dx * nw
                    j = -ydot2 / (1 / m + dx**2 / inertia)
                    bins = [np.floor((v - lo_t[a]) / (hi_t[a] - lo_t[a]) * n) for a, (v, n) in enumerate(((nrr, nr), (r2, nr), (theta2, nt)))]
                    inside = functools.reduce(np.logical_and, [(b >= 0) & (b < n) for b, n in zip(bins, (nr, nr, nt))])
                    ib = [np.clip(np.nan_to_num(b), 0, n - 1).astype(int) for b, n in zip(bins, (nr, nr, nt))]
                    in_tab = inside & occ[eidx[c1, c2], ib[0], ib[1], ib[2]]
                    gap = np.abs(np.pi - np.mod(np.pi - (theta2 - float(model.theta2_hat[c1, c2])), 2 * np.pi))
                    reach = gap < (t0 + k * dt) * float(model.reach_rate)
                    ok = land & (np.cos(phi) < -1e-6) & (r2 > 0) & (ydot2 < 0) & in_tab & reach
                    nth2 = nth + theta2 - np.pi
                    nw2 = nw - dx * j / inertia
                    q = np.where(ok, np.maximum(j, next_value(c2, nth2, nw2, np.where(ok, r2, 0.1), t0 + k * dt)), np.inf)
                    better = q < best
                    best, best_action[better] = np.where(better, q, best), (theta2, k * dt, rdot)
            alive = alive & ~failed & ~stopped
            th, w, r = np.where(alive, nth, th), np.where(alive, nw, w), np.where(alive, nrr, r)
    return best, best_action


def terminal_value(model):
    m, g = float(model.mass), float(model.gravity)
    return lambda c2, th, w, r, t: np.where(w <= 0, 0.0, np_free_fall_value(m, g, th, w, r))


# ----------------------------------------------------------------------------- tests


def one_level_planner(spec, tables, coarse_model, cache):
    succ = graph(spec, [("r_toe", "l_heel"), ("r_toe", "l_toe"), ("r_toe", "hands")])  # stoppers all terminal
    return load_planner(coarse_model, succ, tables, ModelConfig(dt=DT), COARSE, cache, name="onelevel"), succ


def test_one_level_equals_brute_force(spec, tables, coarse_model, tmp_path):
    planner, succ = one_level_planner(spec, tables, coarse_model, tmp_path)
    c1 = spec.part_index("r_toe")
    w0 = np.array([0.3, 0.8, 1.5, 2.5, 3.5])
    s = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], len(w0), 0), stance_state(spec, "one_foot", 1.0))
    s = s.replace(dtheta1=w0.astype(np.float32))
    res = dp.map_batches(lambda x: dp.search_and_step(planner.model, planner.tables, x, planner.succ_lists, COARSE)[0], s, 8)
    ref, ref_action = brute_force(planner.model, succ, c1, s.theta1.astype(float), w0, s.r1.astype(float), 0.0, 3, 5,
                                  terminal_value(planner.model))
    np.testing.assert_allclose(res.value, ref, rtol=2e-4, atol=1e-5)
    landed = res.kind == dp.LAND
    np.testing.assert_allclose(res.action.theta2[landed], ref_action[landed, 0], atol=1e-5)
    np.testing.assert_allclose(res.action.delta, ref_action[:, 1], atol=1e-6)
    np.testing.assert_allclose(res.action.rdot, ref_action[:, 2], atol=1e-7)
    # One level deep the search value is the replayed value.
    replay = planner.replay(s, planner.plan(s))
    np.testing.assert_allclose(np.asarray(replay.max_impulse), ref, rtol=2e-4, atol=1e-5)


def test_two_levels_within_tolerance_and_never_below(spec, tables, coarse_model, tmp_path):
    succ = graph(spec, [("r_toe", "l_heel"), ("l_heel", "l_toe")])
    planner = load_planner(coarse_model, succ, tables, ModelConfig(dt=DT), COARSE, tmp_path, name="twolevel")
    w0 = np.array([0.8, 2.0, 3.0])
    s = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], len(w0), 0), stance_state(spec, "one_foot", 1.0))
    s = s.replace(dtheta1=w0.astype(np.float32))
    value = np.asarray(planner.replay(s, planner.plan(s)).max_impulse)
    model, c_heel = planner.model, spec.part_index("l_heel")

    # The exact second level at every first-level landing, in one batch: record the landings, search
    # them all exhaustively, then run the first level again with those values.
    calls = []

    def record(c2, th, w, r, t):
        calls.append(np.broadcast_arrays(th, w, r, t))
        return np.zeros(calls[-1][0].shape)

    first = (spec.part_index("r_toe"), s.theta1.astype(float), w0, s.r1.astype(float), 0.0, 3, 5)
    brute_force(model, succ, first[0], *first[1:4], 0.0, 3, 5, record)
    th, w, r, t = (np.concatenate([c[i].ravel() for c in calls]) for i in range(4))
    going = (w > 0) & (r > 0.01)
    second = np.zeros(len(th))
    second[going] = brute_force(model, succ, c_heel, th[going], w[going], r[going], t[going], 3, 5, terminal_value(model))[0]
    bounds = iter([0] + list(np.cumsum([c[0].size for c in calls])))

    def replay_second(c2, th, w, r, t):
        lo = next(bounds)
        return second[lo : lo + np.broadcast(th, w, r).size].reshape(np.broadcast(th, w, r).shape)

    exact = brute_force(model, succ, first[0], *first[1:4], 0.0, 3, 5, replay_second)[0]
    assert (value >= exact - 1e-4).all()  # a replayed grid plan is never better than the exhaustive search
    assert (value <= exact + 0.05).all(), (value, exact)  # tables interpolate: stated tolerance 0.05 N s


def test_plans_replay_to_their_impulses(spec, tables, model, tmp_path):
    planner = load_planner(model, spec.successors, tables, ModelConfig(), COARSE, tmp_path, name="full")
    from fallmace.model.initial import make_start_distribution, sample_initial_states

    s, _ = sample_initial_states(make_start_distribution(spec), jax.random.key(5), (40,))
    s = jax.tree.map(np.asarray, s)
    p = planner.plan(s)
    a = planner.replay(s, p)
    b = planner.replay(s, p)
    np.testing.assert_array_equal(np.asarray(a.impulses), np.asarray(b.impulses))
    taken = np.asarray(a.taken) & (np.asarray(p.parts).T >= 0)
    assert np.asarray(a.feasible)[taken].all()  # every planned contact is feasible in the simulator
    # Each planned contact's impulse, recomputed phase by phase.
    from fallmace.model.abstract import Action, phase

    for i in range(0, 40, 7):
        cur = jax.tree.map(lambda x: jnp.asarray(x[i]), s)
        for k in range(planner.depth):
            if p.parts[i, k] < 0:
                break
            cur, tr = phase(planner.model, cur, int(p.parts[i, k]), Action(*(jnp.float32(x[i, k]) for x in (p.actions.theta2, p.actions.delta, p.actions.rdot))))
            assert float(tr.impulse) == pytest.approx(float(a.impulses[k, i]), rel=1e-5, abs=1e-7)
            if bool(tr.done):
                break
    # Failures are scored with the finite torso impact, as in the simulator.
    assert np.isfinite(np.asarray(a.max_impulse)).all() and (np.asarray(a.max_impulse) < 5).all()


def test_finer_nested_grid_is_never_worse(spec, tables, coarse_model, tmp_path):
    planner, _ = one_level_planner(spec, tables, coarse_model, tmp_path)
    fine = DPConfig(n_rdot=5, n_theta2=9, n_theta1=12, n_dtheta1=11, n_r1=4, batch=64, table_method="exact")
    s = jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], 6, 0), stance_state(spec, "one_foot", 1.0))
    s = s.replace(dtheta1=np.linspace(0.3, 4.0, 6).astype(np.float32))
    coarse_v = dp.map_batches(lambda x: dp.search_and_step(planner.model, planner.tables, x, planner.succ_lists, COARSE)[0], s, 8).value
    fine_v = dp.map_batches(lambda x: dp.search_and_step(planner.model, planner.tables, x, planner.succ_lists, fine)[0], s, 8).value
    assert (fine_v <= coarse_v + 1e-6).all()


def test_one_foot_stepping_then_more_contacts(spec, tables, model, tmp_path):
    """2015: a small push is stopped by one step; 3 rad/s needs the swing foot and more (here: heel, then toe)."""
    config = DPConfig(n_rdot=11, n_theta2=11, n_theta1=16, n_dtheta1=15, n_r1=5, batch=128, table_method="exact")
    planner = load_planner(model, spec.successors, tables, ModelConfig(), config, tmp_path, name="bioloidgp")
    s = jax.tree.map(lambda x: np.asarray(x)[None].repeat(2, 0), stance_state(spec, "one_foot", 0.5))
    s = s.replace(dtheta1=np.array([0.5, 3.0], np.float32))
    result = planner.replay(s, planner.plan(s))
    contacts = np.asarray(result.n_contacts)
    assert contacts[0] == 1 and contacts[1] >= 2
    assert bool(np.asarray(result.stopped).all())


def test_experience_tuples(spec, tables, model, tmp_path):
    planner = load_planner(model, spec.successors, tables, ModelConfig(), COARSE, tmp_path, name="full")
    from fallmace.model.initial import make_start_distribution, sample_initial_states

    s, _ = sample_initial_states(make_start_distribution(spec), jax.random.key(9), (30,))
    tuples = experience(planner, s, n_tuples=25)
    assert len(tuples["reward"]) == 25 and tuples["action"].shape == (25, 3)
    assert ((tuples["reward"] > 0) & (tuples["reward"] <= 1)).all()
    assert (tuples["s_c1"] != tuples["next_c1"])[~tuples["done"]].all()  # a landed contact moves the pivot
    path = tmp_path / "dp.npz"
    save_experience(path, tuples, {"seed": 9})
    loaded, meta = load_experience(path)
    assert meta == {"seed": 9} and np.array_equal(loaded["action"], tuples["action"])
    np.savez(tmp_path / "bad.npz", reward=np.ones(3))
    with pytest.raises(ValueError, match="not a DP experience file"):
        load_experience(tmp_path / "bad.npz")


@pytest.mark.parametrize("config, field", [(DPConfig(n_rdot=0), "n_rdot"), (DPConfig(n_theta1=1), "n_theta1"),
                                            (DPConfig(dtheta1_max=-1.0), "dtheta1_max"), (DPConfig(batch=2.5), "batch"),
                                            (DPConfig(table_method="magic"), "table_method")])
def test_bad_dp_config(config, field):
    with pytest.raises(ValueError, match=f"DPConfig.{field}"):
        config.validate()


def test_cyclic_graph_refused(spec, tables, model, tmp_path):
    succ = graph(spec, [("r_toe", "l_heel"), ("l_heel", "r_toe")])
    with pytest.raises(ValueError, match="cycle"):
        load_planner(model, succ, tables, ModelConfig(), COARSE, tmp_path)
