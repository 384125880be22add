"""The deployed query's slow branches against plain references: the fallback's rescue search (``Policy._rescue``:
``one_state.OneStateRescue`` and the critic in small passes) against the whole grid in ``ActionFilter.landing`` with
the critic on every candidate, and the one-state filter's row-by-row search against the nearest-first order of the
whole grid; on states where an untrained network's choices need them."""

import numpy as np
import pytest


@pytest.fixture(scope="module")
def policy(untrained_policy):
    """The numpy export of an untrained network (``conftest.untrained_policy``): it chooses badly often, so the
    filter, the fallback and the rescue work hard."""
    return untrained_policy


def random_rows(spec, n: int, seed: int) -> list[tuple]:
    """States of any contact, rate, rod length and time, as a robot passes them: (c1 int, theta1, dtheta1, r1, t)."""
    rng = np.random.default_rng(seed)
    return [(int(rng.integers(0, len(spec.parts))), float(rng.uniform(-0.6, 1.3)), float(rng.uniform(-0.5, 6.0)),
             float(rng.uniform(0.05, 0.22)), float(rng.uniform(0.0, 0.5))) for _ in range(n)]


def reference_rescue(policy, c1, theta1, dtheta1, r1, t):
    """The rescue search as defined: every candidate of every successor's box through ``ActionFilter.landing`` (one
    rdot at a time), the critic on every candidate that goes on, the first of the grid's highest scores."""
    f = policy.filter
    succ = np.asarray(policy._succ[c1], np.int64)
    if not len(succ):
        return None
    e = succ[:, None, None, None]
    theta2, delta, rdot = f.rescue_grid(c1, succ)
    each = [f.landing(c1, theta1, dtheta1, r1, t, e[:, 0], theta2[:, 0], delta[0], float(rd)) for rd in rdot.ravel()]
    shape = (len(succ), len(each), delta.shape[1], theta2.shape[-1])
    stack = lambda z: np.stack([np.broadcast_to(x, (shape[0], *shape[2:])) for x in z], 1).reshape(-1)  # noqa: E731
    safe, done, impulse = (stack([o[i] for o in each]) for i in range(3))
    th, dth, r, dr = (stack([o[3][i] for o in each]) for i in range(4))
    parts = np.broadcast_to(e, shape).reshape(-1)
    rew = 1.0 / (1.0 + impulse)
    score = np.where(safe & done, rew, -np.inf)
    go = np.flatnonzero(safe & ~done)
    v = policy.values(policy.features(parts[go], th[go], dth[go], r[go], dr[go]))
    score[go] = np.minimum(rew[go], np.max(np.where(policy.successors[parts[go]][:, : policy.n_experts], v, -np.inf), -1))
    best = int(np.argmax(score))
    if not np.isfinite(score[best]):
        return None
    pick = lambda z: float(np.broadcast_to(z, shape).reshape(-1)[best])  # noqa: E731
    return int(parts[best]), np.array([pick(theta2), pick(delta), pick(rdot)])


def test_the_rescue_is_the_whole_grids_choice(policy, spec):
    """The rescue's part and action equal the plain whole-grid search's, bit for bit, on random states (some with
    no safe candidate, some whose best candidate stops in the free phase, most with landings that go on)."""
    rows = random_rows(spec, 160, seed=40)
    found = 0
    for row in rows:
        got, want = policy._rescue(*row), reference_rescue(policy, *row)
        assert (got is None) == (want is None), row
        if got is not None:
            found += 1
            assert got[0] == want[0] and np.array_equal(got[1], want[1]), (row, got, want)
    assert 0.3 * len(rows) < found < len(rows)  # both outcomes are exercised


def test_queries_that_reach_the_rescue_answer_as_the_reference(policy, spec):
    """Whole one-state queries whose fallback finds no safe expert (the slow 1%): with the rescue replaced by the
    reference, every answer is the same; and the one-state filter's choice on their experts' actions is the first
    feasible candidate in the nearest-first order of the whole grid (``ActionFilter.outcome``)."""
    from fallmace.infra.export_format import offsets

    rescued = []
    calls = []
    run = policy._rescue
    policy._rescue = lambda *s: calls.append(s) or run(*s)
    try:
        for c1, theta1, dtheta1, r1, t in random_rows(spec, 400, seed=41):
            calls.clear()
            part, action = policy(c1, theta1, dtheta1, r1, 0.0, t)
            if calls:
                rescued.append(((c1, theta1, dtheta1, r1, 0.0, t), int(part), action))
    finally:
        policy._rescue = run
    assert len(rescued) >= 20, "the untrained network must need the rescue for the test to mean anything"
    policy._rescue = lambda *s: reference_rescue(policy, *(int(s[0]), *(float(x) for x in s[1:])))
    try:
        for row, part, action in rescued:
            p, a = policy(*row)
            assert int(p) == part and np.array_equal(a, action), row
    finally:
        policy._rescue = run
    f, one = policy.filter, policy._one_filter
    off_t, off_d = offsets(f.n_theta2, f.window), offsets(f.n_delta, f.window)
    rng = np.random.default_rng(42)
    for (c1, theta1, dtheta1, r1, _, t), _, _ in rescued:
        c2 = int(rng.choice(policy._succ[c1]))
        lo, hi = f.theta2_lo[c1, c2], f.theta2_hi[c1, c2]
        a_t, a_d, a_r = float(rng.uniform(lo, hi)), float(rng.uniform(f.delta_min, f.delta_max)), 0.5 * f.rdot_max
        span_t, span_d = max(float(hi - lo), 1e-12), f.delta_max - f.delta_min
        theta2 = np.minimum(np.maximum(a_t + off_t * span_t, float(lo)), float(hi))
        delta = np.minimum(np.maximum(a_d + off_d * span_d, f.delta_min), f.delta_max)
        u = np.asarray([((x - a_t) / span_t) ** 2 for x in theta2.tolist()])
        w = np.asarray([((x - a_d) / span_d) ** 2 for x in delta.tolist()])
        ok, failed = f.outcome(c1, theta1, dtheta1, r1, t, c2, theta2[None, :], delta[:, None], a_r)
        order = np.argsort(np.add.outer(w, u).ravel(), kind="stable")
        first = order[ok.ravel()[order]]
        want = ((theta2[first[0] % len(theta2)], delta[first[0] // len(theta2)], not failed.ravel()[first[0]])
                if len(first) else (a_t, a_d, False))
        got = one.filter(c1, theta1, dtheta1, r1, t, c2, a_t, a_d, a_r)
        assert got == tuple(float(x) if i < 2 else bool(x) for i, x in enumerate(want)), (c1, theta1, dtheta1, r1, t, c2)
