"""A per-example computation that few examples of a batch need at a time, costing what they need.

The full-body policy controller asks the MACE policy for the next contact only at
a fall's onset and at each new floor contact: about 5 of a fall's 1,500 physics
steps. Written per fall and ``vmap``-ed over the batch, a ``lax.cond`` on whether
this fall needs the query becomes a select, and every step of every fall pays
for the whole query. ``where_needed`` keeps the per-example code and gives the
batched program what it needs: under ``vmap`` it gathers the examples that need
``f`` into groups of ``slots``, runs ``f`` on those groups only (a
``lax.while_loop`` over as many groups as the step needs, none where no example
does) and scatters the results back.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.custom_batching import custom_vmap


def where_needed(need, f, *args, slots: int = 16):
    """``f(*args)`` where ``need`` (a boolean scalar per example), zeros of its output's shape elsewhere.

    Unbatched: a ``lax.cond``. Under ``vmap``: ``f`` is evaluated on the examples that need it only, ``slots`` at a
    time (``slots`` a static int >= 1), in the order of the batch; the others get zeros. ``f`` must be a function of
    one example (its batched arguments gathered, the others as given) that closes over no traced value: pass those
    (weights, a traced model) in ``args``. Not differentiable (the fall rollouts do not need it)."""
    if slots < 1:
        raise ValueError(f"where_needed: slots must be >= 1; got {slots}")
    out_shape = jax.eval_shape(f, *args)

    def zeros(batch: tuple[int, ...] = ()):
        return jax.tree.map(lambda s: jnp.zeros(batch + s.shape, s.dtype), out_shape)

    @custom_vmap
    def run(need, *args):
        return lax.cond(need, lambda a: f(*a), lambda a: zeros(), args)

    @run.def_vmap
    def batched(axis_size, in_batched, need, *args):
        need_batched, args_batched = in_batched[0], tuple(in_batched[1:])
        need = need if need_batched else jnp.broadcast_to(need, (axis_size,))
        k = min(slots, axis_size)
        n = need.sum()
        # The needing examples' indices first, padded to whole groups with an index past the batch (dropped).
        order = jnp.nonzero(need, size=axis_size + (-axis_size) % k, fill_value=axis_size)[0]
        in_axes = jax.tree.map(lambda b: 0 if b else None, args_batched)

        def group(carry):
            i, out = carry
            sel = lax.dynamic_slice(order, (i * k,), (k,))
            take = jnp.minimum(sel, axis_size - 1)
            sub = jax.tree.map(lambda x, b: x[take] if b else x, args, args_batched)
            res = jax.vmap(f, in_axes=in_axes)(*sub)
            return i + 1, jax.tree.map(lambda o, r: o.at[sel].set(r, mode="drop"), out, res)

        _, out = lax.while_loop(lambda c: c[0] * k < n, group, (jnp.int32(0), zeros((axis_size,))))
        return out, jax.tree.map(lambda _: True, out)

    return run(need, *args)
