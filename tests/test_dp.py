"""The DP planner against an independent numpy brute force, plan replay, grid nesting, 2015 behaviour."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tiers import slow_fixture

from fallmace.config import DPConfig
from fallmace.model import abstract as ab
from fallmace.model.initial import fixed_states, make_start_distribution, stance_state
from fallmace.planning import dp
from fallmace.planning.planner import experience, load_experience, load_planner, save_experience

COARSE = DPConfig(n_rdot=3, n_theta2=5, n_theta1=12, n_dtheta1=11, n_r1=4, batch=64, table_method="exact")
DT = 0.02  # a coarse integrator step keeps the brute force small


@pytest.fixture(scope="module")
def coarse_model(model):
    return model.replace(dt=DT, n_substeps=int(round(1.0 / DT)) + 1)


@slow_fixture(scope="module")
def full_planners(model, tables, tmp_path_factory):
    """Planners of the whole robot (every contact, 5 ms steps) on the COARSE grid, tables filled by each method."""
    cache = tmp_path_factory.mktemp("full-dp")
    return {m: load_planner(model, tables, dataclasses.replace(COARSE, table_method=m), cache, name=f"full-{m}")
            for m in ("exact", "landing")}


def graph(spec, edges):
    succ = np.zeros((len(spec.parts),) * 2, bool)
    for a, b in edges:
        succ[spec.part_index(a), spec.part_index(b)] = True
    return succ


def with_graph(model, succ):
    """The model with another contact graph (the planner plans over ``model.successors``)."""
    return model.replace(successors=jnp.asarray(succ))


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
    for rdot in rdots:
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
                    bins = [np.floor((v - lo_t[a]) / (hi_t[a] - lo_t[a]) * n)
                            for a, (v, n) in enumerate(((nrr, nr), (r2, nr), (theta2, nt)))]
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
    return load_planner(with_graph(coarse_model, succ), tables, COARSE, cache, name="onelevel"), succ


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
    planner = load_planner(with_graph(coarse_model, succ), tables, COARSE, tmp_path, name="twolevel")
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


def test_plans_replay_to_their_impulses(spec, full_planners):
    planner = full_planners["exact"]
    from fallmace.model.initial import make_start_distribution, sample_initial_states

    s, _ = sample_initial_states(make_start_distribution(spec), jax.random.key(5), (40,))
    s = jax.tree.map(np.asarray, s)
    p = planner.plan(s)
    a = planner.replay(s, p)
    b = planner.replay(s, p)
    np.testing.assert_array_equal(np.asarray(a.impulses), np.asarray(b.impulses))
    taken = np.asarray(a.taken) & (np.asarray(p.parts) >= 0)  # time-major (K, B), as the replay
    assert np.asarray(a.feasible)[taken].all()  # every planned contact is feasible in the simulator
    # Each planned contact's impulse, recomputed phase by phase.
    from fallmace.model.abstract import Action, phase

    for i in range(0, 40, 7):
        cur = jax.tree.map(lambda x: jnp.asarray(x[i]), s)
        for k in range(planner.depth):
            if p.parts[k, i] < 0:
                break
            action = Action(*(jnp.float32(x[k, i]) for x in (p.actions.theta2, p.actions.delta, p.actions.rdot)))
            cur, tr = phase(planner.model, cur, int(p.parts[k, i]), action)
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
    coarse_v = dp.map_batches(lambda x: dp.search_and_step(planner.model, planner.tables, x, planner.succ_lists, COARSE)[0],
                              s, 8).value
    fine_v = dp.map_batches(lambda x: dp.search_and_step(planner.model, planner.tables, x, planner.succ_lists, fine)[0],
                            s, 8).value
    assert (fine_v <= coarse_v + 1e-6).all()


@pytest.mark.slow
def test_one_foot_stepping_then_more_contacts(spec, tables, model, tmp_path):
    """2015: a small push is stopped by one step; 3 rad/s needs the swing foot and more (here: heel, then toe)."""
    config = DPConfig(n_rdot=11, n_theta2=11, n_theta1=16, n_dtheta1=15, n_r1=5, batch=128, table_method="exact")
    planner = load_planner(model, tables, config, tmp_path, name="bioloidgp")
    s = jax.tree.map(lambda x: np.asarray(x)[None].repeat(2, 0), stance_state(spec, "one_foot", 0.5))
    s = s.replace(dtheta1=np.array([0.5, 3.0], np.float32))
    result = planner.replay(s, planner.plan(s))
    contacts = np.asarray(result.n_contacts)
    assert contacts[0] == 1 and contacts[1] >= 2
    assert bool(np.asarray(result.stopped).all())


def test_experience_tuples(spec, full_planners, tmp_path):
    planner = full_planners["exact"]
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


def tabled(spec):
    """Parts with a value table: successors of some part that have successors of their own."""
    succ = np.asarray(spec.successors)
    return np.flatnonzero(succ.any(0) & succ.any(1))


def test_landing_tables_agree_with_exact(spec, full_planners):
    """The default fill method (``landing``) against ``exact`` on the COARSE grid (12 x 11 x 4 states, 3 x 5 actions,
    every contact, 5 ms steps): |V_landing - V_exact| over the 3168 cells of the 6 tabled parts.

    Measured (CPU, 2026-12-16): max 4.61 N s, mean 0.351 N s, where the exact values average 1.07 N s; without the
    r1 = r_max row (see the xfail below) max 2.46, mean 0.231. The landing method is conservative: an interpolated
    landing value with any weight on a grid state without a feasible stopper counts as infeasible, so it loses landings
    near every feasibility edge and lies above exact (below it by more than 1e-3 N s in 1% of the cells, by at most
    0.13 N s). Tolerances, about 10% above the measurements: mean 0.40 and max 5.0 N s over all cells, mean 0.26 and
    max 2.75 N s off the r_max row, below exact by at most 0.2 N s.
    """
    rows = tabled(spec)
    exact = np.asarray(full_planners["exact"].tables.values)[rows]
    landing = np.asarray(full_planners["landing"].tables.values)[rows]
    assert exact.shape == (6, 12, 11, 4) and exact[:, :, 1:].mean() > 0.5  # not a comparison of empty tables
    d = np.abs(landing - exact)
    assert d.mean() <= 0.40 and d.max() <= 5.0, (d.mean(), d.max())
    inner = d[..., :-1]
    assert inner.mean() <= 0.26 and inner.max() <= 2.75, (inner.mean(), inner.max())
    assert (landing - exact).min() >= -0.2


def test_landing_and_exact_plans_replay_alike(spec, full_planners):
    """Plans with the two methods' tables on 300 N0 states, replayed: the first level searches the query state
    exactly, so the tables only price the later contacts. Measured (CPU, 2026-12-16): |max impulse difference| max
    0.144 N s, mean 0.0011 N s; 1% of the states differ by more than 1e-3 N s (landing worse in each); mean max
    impulse 0.4645 (exact) and 0.4656 (landing). Tolerances: max 0.25, mean 0.005 N s; at most 5% of the states
    differ by more than 1e-3 N s; the means within 0.5%."""
    states = fixed_states(make_start_distribution(spec), 11, 300)
    j = {m: np.asarray(p.replay(states, p.plan(states)).max_impulse) for m, p in full_planners.items()}
    d = np.abs(j["landing"] - j["exact"])
    assert d.max() <= 0.25 and d.mean() <= 0.005, (d.max(), d.mean())
    assert (d > 1e-3).mean() <= 0.05
    assert j["landing"].mean() == pytest.approx(j["exact"].mean(), rel=0.005)


@pytest.mark.xfail(strict=True, reason="library bug: the value grid's r1 axis ends at r_max (dp.grid_axes), which "
                   "abstract.in_table's half-open [r_min, r_max) bins leave out, so the landing table W has no feasible "
                   "stopper on its whole top r1 row and the landing method loses the landings of the top r1 cell")
def test_top_row_of_the_value_grid_can_land(spec, model, tables):
    """Every r1 of the value grid, r_max included, is a pivot length from which some stopper is in its kinematic table."""
    r_axis = dp.grid_axes(COARSE, tables.config.r_min, tables.config.r_max)[2]
    edges = np.argwhere(np.asarray(spec.successors))
    n_r, n_t = tables.config.r_bins, tables.config.theta2_bins
    cell = lambda lo, hi, n: lo + (np.arange(n) + 0.5) * (hi - lo) / n  # noqa: E731
    r2 = cell(tables.config.r_min, tables.config.r_max, n_r)
    theta2 = cell(tables.config.theta2_min, tables.config.theta2_max, n_t)
    e, a, b = (x.ravel() for x in np.meshgrid(np.arange(len(edges)), r2, theta2, indexing="ij"))
    for r1 in (r_axis[-2], r_axis[-1]):
        inside = ab.in_table(model, jnp.asarray(edges[e, 0]), jnp.asarray(edges[e, 1]), jnp.float32(r1),
                             jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
        assert np.asarray(inside).any(), f"no stopper in the kinematic tables at r1 = {r1}"


@pytest.mark.parametrize("kwargs", [dict(n_rdot=0), dict(n_theta1=1), dict(dtheta1_max=-1.0), dict(batch=2.5),
                                    dict(table_method="magic")])
def test_bad_dp_config(kwargs):
    field = next(iter(kwargs))
    with pytest.raises(ValueError, match=f"DPConfig.{field}"):
        DPConfig(**kwargs)


def test_cyclic_graph_refused(spec, tables, model, tmp_path):
    succ = graph(spec, [("r_toe", "l_heel"), ("l_heel", "r_toe")])
    with pytest.raises(ValueError, match="cycle"):
        load_planner(with_graph(model, succ), tables, COARSE, tmp_path)
