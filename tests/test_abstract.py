"""Physics of the abstract model: invariants, the impulse against rigid-body equations, edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fallmace.model import abstract as ab
from fallmace.model.abstract import Action, FallState, fall_without_stopper, free_phase, impact, phase
from fallmace.model.fall import simulate_fall
from fallmace.model.initial import check_state, stance_state

G = 9.8


def state(c1=0, theta1=0.1, dtheta1=1.0, r1=0.19, dr1=0.0, t=0.0):
    f = jnp.float32
    return FallState(c1=jnp.int32(c1), theta1=f(theta1), dtheta1=f(dtheta1), r1=f(r1), dr1=f(dr1), t=f(t))


def energy(s):  # point-mass energy per unit mass, rod locked
    return 0.5 * s.r1**2 * s.dtheta1**2 + G * s.r1 * np.cos(s.theta1)


def with_integrator(model, integrator, dt):
    return model.replace(integrator=integrator, dt=dt, n_substeps=int(np.ceil(1.0 / dt)) + 1)


def test_rk4_conserves_energy_and_euler_drifts_at_first_order(model):
    s0 = state(theta1=0.1, dtheta1=1.0, r1=0.19)
    e0 = float(energy(s0))
    drift = {}
    for name, dt in [("rk4", 0.005), ("euler", 0.005), ("euler", 0.0025)]:
        end, stopped, failed, _ = free_phase(with_integrator(model, name, dt), s0, jnp.float32(0.2), jnp.float32(0.0))
        assert not stopped and not failed
        assert float(end.theta1) > 0.4  # it really fell
        drift[name, dt] = abs(float(energy(end)) - e0) / e0
    assert drift["rk4", 0.005] < 2e-5
    assert drift["euler", 0.005] < 0.05
    assert 1.6 < drift["euler", 0.005] / drift["euler", 0.0025] < 2.5  # first-order method


def test_two_feet_below_toppling_speed_stops_without_impact(spec, model):
    s = stance_state(spec, "two_feet", 1.0)  # toppling speed about 1.5 rad/s
    knees = spec.part_index("knees")
    parts = jnp.full((3,), knees)
    acts = Action(jnp.full((3,), 2.5), jnp.full((3,), 0.5), jnp.zeros(3))
    r = simulate_fall(model, s, parts, acts)
    assert bool(r.stopped) and not bool(r.failed)
    assert float(r.max_impulse) == 0.0 and float(r.min_reward) == 1.0
    assert not bool(r.landed.any())
    # Above the toppling speed the body does not rotate back by itself.
    j, stopped = fall_without_stopper(model, stance_state(spec, "two_feet", 2.0))
    assert not bool(stopped) and float(j) > 1.0


def test_fractional_delta_lands_between_whole_steps(model):
    s0 = state(theta1=0.1, dtheta1=1.0)
    ends = [free_phase(model, s0, jnp.float32(d), jnp.float32(0.01))[0] for d in (0.010, 0.0125, 0.015)]
    th = [float(e.theta1) for e in ends]
    assert th[0] < th[1] < th[2]
    assert float(ends[1].t) == pytest.approx(0.0125, abs=1e-6)
    assert float(ends[1].r1) == pytest.approx(0.19 + 0.01 * 0.0125, abs=1e-6)


def rigid_body_impact(m, inertia, theta1, dtheta1, r1, rdot, theta2):
    """Independent: a rigid body with a vertical, perfectly inelastic impulse at the tip (numpy, float64)."""
    com = r1 * np.array([np.sin(theta1), np.cos(theta1)])
    direction = np.array([np.sin(theta1 + theta2), np.cos(theta1 + theta2)])
    length = -com[1] / direction[1]  # tip on the ground
    d = length * direction  # COM -> tip
    v = rdot * np.array([np.sin(theta1), np.cos(theta1)]) + r1 * dtheta1 * np.array([np.cos(theta1), -np.sin(theta1)])
    omega = -dtheta1  # counter-clockwise positive; theta grows clockwise
    # Unknowns (dvx, dvy, domega, j): m dvx = 0; m dvy = j; I domega = d_x j; tip vy after = 0.
    a = np.array([[m, 0, 0, 0], [0, m, 0, -1], [0, 0, inertia, -d[0]], [0, 1, d[0], 0]], float)
    b = np.array([0, 0, 0, -(v[1] + omega * d[0])])
    dvx, dvy, domega, j = np.linalg.solve(a, b)
    return j, -(omega + domega), length


def test_impulse_matches_rigid_body_equations(model):
    rng = np.random.default_rng(0)
    m, inertia = float(model.mass), float(model.inertia)
    checked = 0
    for _ in range(200):
        th1, w, r1, rdot, th2 = rng.uniform([-0.5, 0.1, 0.05, -0.03, 1.6], [1.2, 6.0, 0.25, 0.03, 3.1])
        if np.cos(th1 + th2) > -0.05:
            continue
        j, ydot2, new_th, new_w, r2, new_dr, hits = impact(model, *(jnp.float32(x) for x in (th1, w, r1, rdot, th2)))
        ref_j, ref_w, ref_r2 = rigid_body_impact(m, inertia, th1, w, r1, rdot, th2)
        assert bool(hits)
        assert float(j) == pytest.approx(ref_j, rel=1e-4, abs=1e-6)
        assert float(new_w) == pytest.approx(ref_w, rel=1e-4, abs=1e-5)
        assert float(r2) == pytest.approx(ref_r2, rel=1e-5)
        assert float(new_th) == pytest.approx(ab.np.pi - np.mod(np.pi - (th1 + th2 - np.pi), 2 * np.pi), abs=1e-5)
        # j > 0 exactly when the tip moves down
        assert (float(j) > 0) == (float(ydot2) < 0)
        # Post-impact angular velocity follows dtheta1' = dtheta1 - (x2 - x1) j / I.
        dx = float(r2) * np.sin(th1 + th2)
        assert float(new_w) == pytest.approx(w - dx * float(j) / inertia, rel=1e-4, abs=1e-5)
        checked += 1
    assert checked > 100


def test_phase_takes_the_impact_into_the_next_state(spec, model):
    s = stance_state(spec, "one_foot", 0.5)
    c2 = spec.part_index("l_toe")
    a = Action(jnp.float32(2.3), jnp.float32(0.215), jnp.float32(-0.015))
    nxt, tr = phase(model, s, c2, a)
    assert bool(tr.feasible) and bool(tr.landed) and float(tr.impulse) > 0
    end, *_ = free_phase(model, s, a.delta, a.rdot)
    j, _, th, w, r2, dr, _ = impact(model, end.theta1, end.dtheta1, end.r1, a.rdot, a.theta2)
    assert int(nxt.c1) == c2 and float(nxt.r1) == pytest.approx(float(r2)) and float(nxt.theta1) == pytest.approx(float(th))
    assert float(nxt.dtheta1) == pytest.approx(float(w)) and float(nxt.t) == pytest.approx(0.215, abs=1e-5)
    assert float(tr.impulse) == pytest.approx(float(j))
    assert float(tr.reward) == pytest.approx(1 / (1 + float(j)))


def random_states_actions(key, n, n_parts, edges=None):
    k = jax.random.split(key, 8)
    u = lambda i, lo, hi: jax.random.uniform(k[i], (n,), minval=lo, maxval=hi)  # noqa: E731
    s = FallState(c1=jax.random.randint(k[0], (n,), 0, n_parts), theta1=u(1, -1.5, 1.5), dtheta1=u(2, -1.0, 30.0),
                  r1=u(3, 0.02, 0.3), dr1=u(4, -0.5, 0.5), t=u(5, 0.0, 2.0))
    a = Action(theta2=u(6, -0.5, 3.6), delta=u(7, -0.1, 1.3), rdot=jax.random.uniform(k[7], (n,), minval=-0.06, maxval=0.06))
    c2 = jax.random.randint(k[6], (n,), 0, n_parts)
    if edges is not None:  # half the samples along graph edges, actions in the edge's usual range
        e = jax.random.randint(k[5], (n,), 0, len(edges))
        half = jnp.arange(n) < n // 2
        s = s.replace(c1=jnp.where(half, edges[e, 0], s.c1), theta1=jnp.where(half, s.theta1 / 6, s.theta1),
                      dtheta1=jnp.where(half, s.dtheta1 / 6, s.dtheta1), r1=jnp.where(half, 0.1 + s.r1 / 3, s.r1))
        c2 = jnp.where(half, edges[e, 1], c2)
        a = a.replace(theta2=jnp.where(half, 1.5 + a.theta2 / 3, a.theta2), delta=jnp.where(half, jnp.abs(a.delta) / 3, a.delta))
    return s, c2, a


def test_vmapped_phase_equals_per_element(model):
    s, c2, a = random_states_actions(jax.random.key(1), 16, model.n_parts)
    batched = jax.jit(jax.vmap(lambda s, c, a: phase(model, s, c, a)))(s, c2, a)
    single = jax.jit(lambda s, c, a: phase(model, s, c, a))
    for i in range(16):
        one = single(*jax.tree.map(lambda x: x[i], (s, c2, a)))
        jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x[i]), np.asarray(y), rtol=1e-6, atol=1e-7), batched, one)
    # The elementwise code also takes the batch directly.
    direct = jax.jit(lambda s, c, a: phase(model, s, c, a))(s, c2, a)
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7), batched, direct)


def test_no_nan_over_100k_random_states_and_actions(model):
    s, c2, a = random_states_actions(jax.random.key(2), 100_000, model.n_parts,
                                     jnp.asarray(np.argwhere(np.asarray(model.successors))))
    nxt, tr = jax.jit(lambda s, c, a: phase(model, s, c, a))(s, c2, a)
    for leaf in jax.tree.leaves((nxt, tr)):
        assert np.isfinite(np.asarray(leaf, float)).all()
    reasons, feasible = np.asarray(tr.reasons), np.asarray(tr.feasible)
    already = np.asarray(s.dtheta1) <= 0
    assert ((reasons == 0) == feasible).all()
    # Infeasible actions are flagged and scored by the no-stopper rule, never clipped into the box.
    outside = ~np.asarray(ab.in_action_box(model, s.c1, c2, a)) & ~already
    assert (reasons[outside] & ab.OUT_OF_BOX).all()
    non_edge = ~np.asarray(model.successors)[np.asarray(s.c1), np.asarray(c2)] & ~already
    assert (reasons[non_edge] & ab.NOT_AN_EDGE).all()
    j_free, _ = fall_without_stopper(model, s)
    infeasible = ~feasible & ~already
    np.testing.assert_allclose(np.asarray(tr.impulse)[infeasible], np.asarray(j_free)[infeasible], rtol=1e-6)
    assert infeasible.sum() > 1000 and (feasible & ~already & np.asarray(tr.landed)).sum() > 500
    assert (np.asarray(tr.impulse) >= 0).all()


@pytest.mark.parametrize("integrator, rel", [("euler", 0.01), ("rk4", 0.001)])
def test_failure_scores_the_torso_impact(model, integrator, rel):
    """Locked rod from near vertical: it lies flat within the phase; the torso impulse m r1 dtheta_flat at the
    crossing, integrated at 5 ms, agrees with the closed form of energy conservation: within 1% with explicit Euler
    (the model's default; measured 0.26%, a first-order error), within 0.1% with RK4 (measured 0.04%)."""
    s = state(theta1=0.3, dtheta1=2.0, r1=0.19)
    end, stopped, failed, j = free_phase(with_integrator(model, integrator, 0.005), s, jnp.float32(1.0), jnp.float32(0.0))
    j_closed, closed_stopped = fall_without_stopper(model, s)
    assert bool(failed) and not bool(stopped) and not bool(closed_stopped)
    assert float(j) == pytest.approx(float(j_closed), rel=rel)
    assert 1.5 < float(j_closed) < 3.0  # about 2 N s for BioloidGP
    # An infeasible action is scored with the same rule from the state.
    nxt, tr = phase(model, s, 0, Action(jnp.float32(2.0), jnp.float32(2.0), jnp.float32(0.0)))
    assert bool(tr.done) and bool(tr.failed) and not bool(tr.feasible) and tr.reasons & ab.OUT_OF_BOX
    assert float(tr.impulse) == pytest.approx(float(j_closed))


def test_stopped_rule_within_a_phase(model):
    s = state(theta1=-0.2, dtheta1=0.5, r1=0.18)
    end, stopped, failed, _ = free_phase(model, s, jnp.float32(1.0), jnp.float32(0.0))
    assert bool(stopped) and not bool(failed) and float(end.dtheta1) <= 0 and float(end.t) < 1.0


def test_plan_replay_matches_phase_by_phase(spec, model):
    s = stance_state(spec, "one_foot", 2.0)
    P = spec.part_index
    parts = jnp.array([P("l_heel"), P("l_toe"), P("hands")])
    acts = Action(jnp.array([2.6, 2.6, 1.5]), jnp.array([0.2, 0.03, 0.2]), jnp.array([0.0, 0.0, -0.01]))
    r = simulate_fall(model, s, parts, acts)
    cur, impulses, done = s, [], False
    for k in range(3):
        cur, tr = phase(model, cur, parts[k], jax.tree.map(lambda x: x[k], acts))
        impulses.append(float(tr.impulse))
        done = bool(tr.done)
        if done:
            break
    np.testing.assert_allclose(np.asarray(r.impulses[: len(impulses)]), impulses, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(r.taken), np.arange(3) < len(impulses))
    # The plan's end: a fall still going lies flat with no stopper (the closed form); one that ended gets nothing more.
    terminal = 0.0 if done else float(fall_without_stopper(model, cur)[0])
    assert float(r.terminal_impulse) == pytest.approx(terminal, abs=1e-7)
    assert float(r.max_impulse) == pytest.approx(max(impulses + [terminal]), rel=1e-6)


def test_check_state_names_the_field(model):
    good = state()
    check_state(good, model.n_parts)
    for field, value, message in [("r1", -0.1, "FallState.r1"), ("theta1", 2.0, "FallState.theta1"),
                                  ("dtheta1", float("nan"), "FallState.dtheta1"), ("c1", 42, "FallState.c1"),
                                  ("t", -1.0, "FallState.t")]:
        with pytest.raises(ValueError, match=message):
            check_state(good.replace(**{field: jnp.asarray(value)}), model.n_parts)


# ----------------------------------------------------------------------------- states outside the domain

BAD_FLOATS = (np.nan, np.inf, -np.inf)
_phase_jit = jax.jit(phase)
_replay_jit = jax.jit(simulate_fall)
_no_stopper_jit = jax.jit(fall_without_stopper)


def _landing(spec, model):
    """A state on the last body part with an action that lands its stopper: (state, c2, action), shapes (1,)."""
    last = model.n_parts - 1
    s = FallState(c1=jnp.full((4000,), last, jnp.int32), theta1=jnp.full(4000, 0.1), dtheta1=jnp.full(4000, 2.0),
                  r1=jnp.full(4000, 0.18), dr1=jnp.zeros(4000), t=jnp.zeros(4000))
    succ = np.nonzero(np.asarray(model.successors)[last])[0]
    rng = np.random.default_rng(0)
    c2 = jnp.asarray(rng.choice(succ, 4000), jnp.int32)
    lo, hi = ab.action_box(model, s.c1, c2)
    a = Action.from_array(lo + jnp.asarray(rng.uniform(0, 1, (4000, 3)), jnp.float32) * (hi - lo))
    _, tr = _phase_jit(model, s, c2, a)
    i = int(np.argmax(np.asarray(tr.landed)))
    assert bool(tr.landed[i])
    one = lambda x: x[i : i + 1]  # noqa: E731
    return jax.tree.map(one, s), one(c2), jax.tree.map(one, a)


@pytest.fixture(scope="module")
def landing(spec, model):
    return _landing(spec, model)


def _corrupted(s0, cases):
    """A batch: s0 (shape (1,)) once per (field, value) of ``cases``, that field set to that value."""
    cols = {f: np.repeat(np.asarray(getattr(s0, f)), len(cases)) for f in ("c1", "theta1", "dtheta1", "r1", "dr1", "t")}
    for k, (field, value) in enumerate(cases):
        cols[field][k] = value
    return FallState(**{f: jnp.asarray(v) for f, v in cols.items()})


def test_non_finite_states_are_invalid_never_a_perfect_score(spec, model, landing):
    """theta1 = NaN used to score impulse 0 and reward 1 (a perfect fall); every non-finite field now flags the
    state INVALID_STATE with a NaN impulse, in one phase, a replayed plan, and the no-stopper rule."""
    s0, c2, a = landing
    cases = [(f, bad) for f in ("theta1", "dtheta1", "r1", "dr1", "t") for bad in BAD_FLOATS]
    s = _corrupted(s0, [("theta1", float(s0.theta1[0]))] + cases)  # row 0: the valid state itself
    n = len(cases) + 1
    c2, a = jnp.repeat(c2, n), jax.tree.map(lambda x: jnp.repeat(x, n), a)
    _, tr = _phase_jit(model, s, c2, a)
    assert bool(tr.landed[0]) and np.isfinite(float(tr.impulse[0])) and not int(tr.reasons[0])
    bad = slice(1, None)
    assert (np.asarray(tr.reasons)[bad] & ab.INVALID_STATE).all()
    assert not np.asarray(tr.feasible)[bad].any() and np.asarray(tr.done)[bad].all() and not np.asarray(tr.landed)[bad].any()
    assert not np.asarray(tr.stopped)[bad].any() and not np.asarray(tr.failed)[bad].any()
    assert np.isnan(np.asarray(tr.impulse)[bad]).all()
    parts = jnp.stack([c2, jnp.full_like(c2, -1)])
    plan = jax.tree.map(lambda x: jnp.stack([x, jnp.zeros_like(x)]), a)
    for p in (parts, jnp.full_like(parts, -1)):  # the plan, and no contact at all (the no-stopper rule)
        r = _replay_jit(model, s, p, plan)
        assert bool(r.valid[0]) and np.isfinite(float(r.max_impulse[0]))
        assert not np.asarray(r.valid)[bad].any() and np.isnan(np.asarray(r.max_impulse)[bad]).all()
        assert np.isnan(np.asarray(r.min_reward)[bad]).all()
        assert not np.asarray(r.stopped)[bad].any() and not np.asarray(r.failed)[bad].any()
    j, stopped = _no_stopper_jit(model, s)
    rows = [k + 1 for k, (f, _) in enumerate(cases) if f in ("theta1", "dtheta1", "r1")]
    assert np.isnan(np.asarray(j)[rows]).all() and not np.asarray(stopped)[rows].any()


def test_part_index_out_of_range_never_wraps_or_clamps(spec, model, landing):
    """c1 = -1 used to act as the last part (and c1 = P as the last part, clamped); now both are invalid states. A
    c2 outside [0, P) is not an edge."""
    s0, c2, a = landing
    last, n_parts = int(s0.c1[0]), model.n_parts
    assert last == n_parts - 1
    c1s = [last, -1, n_parts, -n_parts - 1]
    s = _corrupted(s0, [("c1", c) for c in c1s])
    _, tr = _phase_jit(model, s, jnp.repeat(c2, 4), jax.tree.map(lambda x: jnp.repeat(x, 4), a))
    assert bool(tr.landed[0]) and np.isfinite(float(tr.impulse[0]))
    assert (np.asarray(tr.reasons)[1:] & ab.INVALID_STATE).all() and np.isnan(np.asarray(tr.impulse)[1:]).all()
    assert not np.asarray(tr.landed)[1:].any()
    c2s = jnp.asarray([int(c2[0]), int(c2[0]) - n_parts, int(c2[0]) + n_parts], jnp.int32)
    _, tr = _phase_jit(model, jax.tree.map(lambda x: jnp.repeat(x, 3), s0), c2s, jax.tree.map(lambda x: jnp.repeat(x, 3), a))
    assert bool(tr.landed[0]) and (np.asarray(tr.reasons)[1:] & ab.NOT_AN_EDGE).all() and not np.asarray(tr.landed)[1:].any()


def _bad_value(field, n_parts):
    """A value outside the model's domain for ``field``: non-finite, or for c1 a part index outside [0, P)."""
    if field == "c1":
        return st.one_of(st.integers(-(10**6), -1), st.integers(n_parts, 10**6))
    return st.sampled_from(BAD_FLOATS)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), field=st.sampled_from(["c1", "theta1", "dtheta1", "r1", "dr1", "t"]), i=st.integers(0, 63))
def test_any_invalid_entry_is_flagged_and_unscored_the_rest_unchanged(model, data, field, i):
    """Property: in a batch of valid states, corrupting one entry of one field (a non-finite value; for c1 a part
    index below 0 or at least P) flags exactly that state invalid, scores it NaN, and leaves the others' outcome
    as it was."""
    bad = data.draw(_bad_value(field, model.n_parts))
    s, c2, a = _batch64(model)
    col = np.asarray(getattr(s, field)).copy()
    col[i] = bad
    _, ref = _phase_jit(model, s, c2, a)
    _, tr = _phase_jit(model, s.replace(**{field: jnp.asarray(col)}), c2, a)
    invalid = (np.asarray(tr.reasons) & ab.INVALID_STATE) != 0
    assert invalid[i] and invalid.sum() == 1
    assert np.isnan(np.asarray(tr.impulse)[i]) and not np.asarray(tr.stopped)[i] and not np.asarray(tr.failed)[i]
    keep = np.arange(64) != i
    np.testing.assert_array_equal(np.asarray(tr.impulse)[keep], np.asarray(ref.impulse)[keep])
    np.testing.assert_array_equal(np.asarray(tr.reasons)[keep], np.asarray(ref.reasons)[keep])


_BATCH = {}


def _batch64(model):
    if "b" not in _BATCH:
        _BATCH["b"] = random_states_actions(jax.random.key(11), 64, model.n_parts,
                                            jnp.asarray(np.argwhere(np.asarray(model.successors))))
    return _BATCH["b"]
