"""Process-level JAX settings: ``runtime.start_backends`` leaves XLA's CPU pool at one thread (the guard against the
batched-Cholesky deadlock of docs/rl.md) and the process's CPU affinity as it was."""

import os
import subprocess
import sys
import textwrap

import pytest

from fallmace.infra import runtime

PROBE = textwrap.dedent("""
    import collections, json, os
    from fallmace.infra.runtime import start_backends
    before = sorted(os.sched_getaffinity(0))
    started = start_backends()
    import jax, jax.numpy as jnp
    x = jnp.broadcast_to(jnp.eye(8) * 2.0, (64, 8, 8))
    chol = jax.jit(jnp.linalg.cholesky)(x)
    pool = collections.Counter(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))
    print(json.dumps({"started": started, "again": start_backends(), "before": before,
                      "after": sorted(os.sched_getaffinity(0)), "pool": pool["tf_XLAEigen"],
                      "err": float(jnp.max(jnp.abs(chol - jnp.sqrt(2.0) * jnp.eye(8))))}))
""")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is a Linux interface")
def test_start_backends_leaves_one_pool_thread_and_the_affinity_as_it_was():
    import json

    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    old = runtime.lapack_splits_batches()
    assert got["started"] is old and got["again"] is False  # a second call (backends started) does nothing
    assert got["after"] == got["before"]  # compilation and the rest of the process keep every core
    if old:
        assert got["pool"] == 1
    assert got["err"] < 1e-5
