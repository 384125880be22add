"""The fast deployed query: the one-state search against the grid filter, one state against the batch, the free
phase's early-ending loop against every step, and the scalar input check against the array one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.infra.state_domain import check_fields, check_scalars
from fallmace.model.abstract import Action, phase
from fallmace.model.initial import make_start_distribution, sample_initial_states


@pytest.fixture(scope="module")
def policy(untrained_policy):
    """The numpy export of an untrained network (``conftest.untrained_policy``): it chooses badly often, so the
    filter, the fallback and the rescue work hard."""
    return untrained_policy


def random_rows(spec, n: int, seed: int) -> list[tuple]:
    """States of any contact, rate, rod speed and time, as a robot passes them: (c1 int, five floats)."""
    rng = np.random.default_rng(seed)
    return [(int(rng.integers(0, len(spec.parts))), float(rng.uniform(-0.6, 1.3)), float(rng.uniform(-0.5, 6.0)),
             float(rng.uniform(0.05, 0.22)), float(rng.uniform(-0.05, 0.05)), float(rng.uniform(0.0, 0.5)))
            for _ in range(n)]


def test_the_one_state_search_equals_the_grid_filter(policy, spec):
    """Nearest-first with early exit finds the grid's argmin, and the same safety, on random states and actions
    (boxes, deltas up to 1 s, every rod speed); in Python floats and numpy float64 alike."""
    from fallmace.deploy.one_state import OneStateFilter

    f = policy.filter
    one = OneStateFilter(f)
    rng = np.random.default_rng(0)
    diff, n, found = 0, 0, 0
    for c1, theta1, dtheta1, r1, _, t in random_rows(spec, 1500, seed=1):
        succ = np.nonzero(f.successors[c1, : spec.n_experts])[0]
        if not len(succ):
            continue
        c2 = int(rng.choice(succ))
        a = np.array([rng.uniform(f.theta2_lo[c1, c2], f.theta2_hi[c1, c2]), rng.uniform(f.delta_min, f.delta_max),
                      rng.uniform(-1.2, 1.2) * f.rdot_max])
        arr = lambda x: np.asarray([x])  # noqa: E731
        grid, grid_safe = f.filter(arr(c1), arr(theta1), arr(dtheta1), arr(r1), arr(t), arr(c2), a[None])
        theta2, delta, safe = one.filter(c1, theta1, dtheta1, r1, t, c2, *a)
        n += 1
        found += bool(np.any(grid[0, :2] != a[:2]))
        diff += (theta2, delta, safe) != (grid[0, 0], grid[0, 1], bool(grid_safe[0]))
    assert n > 1000 and found > 0.05 * n  # the filter moved some of the actions
    assert diff <= 0.002 * n  # a candidate within rounding of a table cell's edge may differ


def test_one_state_equals_the_batch(policy, spec):
    """A query of one state (Python numbers: the fast path) answers as the same state in a batch; the untrained
    network makes the fallback try other experts on many of them."""
    rows = random_rows(spec, 2000, seed=2)
    cols = [np.asarray([r[i] for r in rows]) for i in range(6)]
    part_b, action_b = policy(*cols)
    singles = [policy(*r) for r in rows]
    part_s = np.asarray([int(p) for p, _ in singles])
    action_s = np.asarray([a for _, a in singles])
    same = (part_s == part_b) & (np.abs(action_s - action_b).max(-1) < 1e-9)
    assert same.mean() >= 0.995
    # The fallback acted: the chosen part is not always the best-valued successor.
    x = policy.features(*cols[:5])
    v = np.where(policy.successors[cols[0]][:, : spec.n_experts], policy.values(x), -np.inf)
    going = part_b >= 0
    assert np.sum(part_b[going] != np.argmax(v, -1)[going]) >= 5
    # Without the filter, one state is the batch's network output to rounding, and 0-d arrays take the same path.
    raw_b = policy(*cols, apply_filter=False)[1]
    raw_s = np.asarray([policy(*r, apply_filter=False)[1] for r in rows])
    np.testing.assert_allclose(raw_s, raw_b, atol=1e-12)
    p0, a0 = policy(*(np.asarray(x) for x in rows[0]))
    assert int(p0) == part_s[0] and np.array_equal(a0, action_s[0])


def test_the_free_phase_loop_ends_early_with_the_same_result(spec, model):
    """The free phase stops at the last step any entry needs (or when all are frozen); the result equals stepping
    every one of the n_substeps steps (a step past an entry's delta is a no-op), for unrolls that divide the step
    count and that do not."""
    from fallmace.model import abstract

    s, _ = sample_initial_states(make_start_distribution(spec), jax.random.key(5), (256,))
    k = jax.random.split(jax.random.key(6), 4)
    s = s.replace(c1=jax.random.randint(k[0], (256,), 0, len(spec.parts)))
    c2 = jax.random.randint(k[1], (256,), 0, spec.n_experts)
    delta = jnp.concatenate([jax.random.uniform(k[2], (128,), maxval=0.15), jax.random.uniform(k[2], (128,), maxval=1.2)])
    rdot = jax.random.uniform(k[3], (256,), minval=-0.03, maxval=0.03)
    n = model.n_substeps

    def every_step(model, state, delta, rdot):
        # The definition: n_substeps guarded steps, as a plain scan.
        dt = model.dt
        n_whole = jnp.floor(delta / dt + 1e-4)
        rest = jnp.maximum(delta - n_whole * dt, 0.0)
        rest = jnp.where(rest > 1e-4 * dt, rest, 0.0)
        y0 = (state.theta1, state.dtheta1, state.r1, state.t)

        def step(carry, i):
            (th, w, r, t), stopped, failed = carry
            h = jnp.where(i < n_whole, dt, jnp.where(i == n_whole, rest, 0.0))
            active = ~stopped & ~failed & (h > 0)
            (nt, nw, nr), now_failed, now_stopped, _ = abstract.advance(model, th, w, r, rdot, h)
            y = tuple(jnp.where(active, a, b) for a, b in zip((nt, nw, nr, t + h), (th, w, r, t)))
            return (y, stopped | (active & now_stopped), failed | (active & now_failed)), None

        (y, stopped, failed), _ = jax.lax.scan(step, (y0, y0[1] <= 0, jnp.zeros_like(y0[1], bool)), jnp.arange(n))
        return y, stopped, failed

    ref = jax.jit(every_step)(model, s, delta, rdot)
    for unroll in (1, 4, 7):
        end, stopped, failed, _ = jax.jit(abstract.free_phase)(model.replace(unroll=unroll), s, delta, rdot)
        for a, b in zip((end.theta1, end.dtheta1, end.r1, end.t), ref[0]):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(stopped), np.asarray(ref[1]))
        np.testing.assert_array_equal(np.asarray(failed), np.asarray(ref[2]))
    # And a whole phase: the same transition for another unroll.
    a = Action(theta2=jnp.zeros(256), delta=delta, rdot=rdot)
    _, t1 = jax.jit(phase)(model, s, c2, a)
    _, t4 = jax.jit(phase)(model.replace(unroll=4), s, c2, a)
    for x, y in zip(jax.tree.leaves(t1), jax.tree.leaves(t4)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_scalar_input_check_agrees_with_the_array_check():
    good = dict(c1=3, theta1=0.2, dtheta1=1.5, r1=0.18, dr1=0.0, t=0.1)
    fast = check_scalars(good, 9)
    assert fast == good and type(fast["c1"]) is int
    assert {k: v.item() for k, v in check_fields(good, 9).items()} == good
    # A bad or non-Python value leaves the fast path (None): the array path then raises or takes it.
    for bad in (dict(good, c1=9), dict(good, c1=1.5), dict(good, c1=True), dict(good, theta1=2.0), dict(good, r1=0.0),
                dict(good, t=-0.1), dict(good, dtheta1=float("nan")), dict(good, theta1=np.float64(0.1))):
        assert check_scalars(bad, 9) is None
    assert check_scalars(dict(good, c1=2.0), 9)["c1"] == 2
