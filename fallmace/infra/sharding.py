"""Batch axes laid over a one-axis ``jax.sharding.Mesh`` of devices: the one code path for 1 CPU, 1 GPU or many.

Every batched workload (DP plans and value-table sweeps, training rollouts and
minibatches, MJX fall sweeps) puts its leading batch axis on the mesh axis
``"batch"`` and replicates everything else (parameters, tables, models); the
compiler inserts the collectives (gradient sums, gathers into the replay
buffer). With one device the mesh has one device and this is a no-op.

A batch whose size does not divide the device count is padded with copies of
its first row (real states, so the padding cannot make NaNs) and the padding is
cut off again before any result is used (``pad_batch`` / ``take``).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH = "batch"


def make_mesh(devices=None) -> Mesh:
    """A one-axis mesh ``("batch",)`` over ``devices`` (default: all of this process's devices)."""
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (BATCH,))


def global_mesh() -> Mesh:
    """A mesh over every device of every process (``jax.distributed``); equals ``make_mesh()`` in one process."""
    return make_mesh(jax.devices())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(BATCH))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def padded_size(n: int, mesh: Mesh) -> int:
    """The smallest multiple of the mesh's device count that holds ``n`` rows."""
    d = mesh.devices.size
    return max(d, -(-n // d) * d)


def pad_batch(tree, size: int):
    """Pad every leaf's leading axis to ``size`` with copies of its first row (numpy or jax leaves)."""

    def pad(x):
        m = x.shape[0]
        if m == size:
            return x
        lib = np if isinstance(x, np.ndarray) else jax.numpy
        return lib.concatenate([x, lib.repeat(x[:1], size - m, 0)])

    return jax.tree.map(pad, tree)


def put_batch(tree, mesh: Mesh):
    """Pad a host batch to the mesh and place it batch-sharded: (sharded tree, number of real rows)."""
    n = int(jax.tree.leaves(tree)[0].shape[0])
    tree = pad_batch(jax.tree.map(np.asarray, tree), padded_size(n, mesh))
    return jax.device_put(tree, batch_sharding(mesh)), n


def replicate(tree, mesh: Mesh):
    """Place a host pytree whole on every device of the mesh (parameters, tables)."""
    return jax.device_put(jax.tree.map(np.asarray, tree), replicated(mesh))


def constrain_batch(tree, mesh: Mesh):
    """Inside ``jit``: shard the leading axis of every leaf over the mesh (sizes must divide it: ``padded_size``)."""
    return jax.lax.with_sharding_constraint(tree, batch_sharding(mesh))


def replicate_key(key, mesh: Mesh):
    """A PRNG key (or a stack of keys) placed on every device of the mesh."""
    return jax.random.wrap_key_data(replicate(jax.random.key_data(key), mesh))
