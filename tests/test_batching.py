"""``infra.batching.where_needed``: under ``vmap`` it computes only where needed and gives what the dense computation
gives there, inside ``lax.scan`` and ``jit`` as the fall rollouts use it, with more needing examples than slots."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.infra.batching import where_needed


def _f(x, w):
    return {"a": jnp.sin(x * w).sum(-1), "b": (x * 2).astype(jnp.float32), "n": jnp.int32(7)}


def _rollouts(xs, w, sparse: bool, slots: int):
    def per(x, w):
        def step(c, t):
            need = (t % 5 == 0) | (x[0] > t / 10)  # bursts: every example at t = 0, 5, 10, ...
            if sparse:
                o = where_needed(need, _f, x + t, w, slots=slots)
            else:
                o = jax.tree.map(lambda v: jnp.where(need, v, jnp.zeros_like(v)), _f(x + t, w))
            return c + o["a"] + o["b"].sum() + o["n"], None

        return jax.lax.scan(step, 0.0, jnp.arange(12))[0]

    return jax.jit(jax.vmap(per, in_axes=(0, None)))(xs, w)


@pytest.mark.parametrize("slots", [1, 4, 64])
def test_under_vmap_it_is_the_dense_computation_where_needed(slots):
    xs = jax.random.normal(jax.random.PRNGKey(0), (37, 5))
    w = jnp.float32(1.3)
    np.testing.assert_array_equal(_rollouts(xs, w, True, slots), _rollouts(xs, w, False, slots))


def test_unbatched_it_is_a_cond_and_it_refuses_no_slots():
    x, w = jnp.arange(3.0), jnp.float32(0.5)
    assert float(where_needed(jnp.bool_(True), _f, x, w)["a"]) == pytest.approx(float(_f(x, w)["a"]))
    assert float(where_needed(jnp.bool_(False), _f, x, w)["a"]) == 0.0
    with pytest.raises(ValueError, match="slots"):
        where_needed(jnp.bool_(True), _f, x, w, slots=0)


def test_it_runs_f_on_the_needing_examples_only():
    """The batched program evaluates ``f`` on ceil(needing / slots) groups: none where no example needs it."""
    seen = []

    def f(x):
        jax.debug.callback(lambda v: seen.append(np.asarray(v)), x)
        return x * 2

    need = jnp.asarray([False, True, False, True, True, False])
    out = jax.jit(jax.vmap(lambda n, x: where_needed(n, f, x, slots=2)))(need, jnp.arange(6.0))
    jax.effects_barrier()
    np.testing.assert_array_equal(out, [0, 2, 0, 6, 8, 0])
    assert len(seen) == 4  # three needing examples: two groups of two slots (the callback runs per slot)
    seen.clear()
    jax.jit(jax.vmap(lambda n, x: where_needed(n, f, x, slots=2)))(jnp.zeros(6, bool), jnp.arange(6.0))
    jax.effects_barrier()
    assert seen == []
