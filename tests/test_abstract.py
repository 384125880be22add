"""Physics of the abstract model: invariants, the impulse against rigid-body equations, edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
