"""Several hosts: ``jax.distributed`` from environment variables, one process per host.

    FALLMACE_COORDINATOR=host0:12355 FALLMACE_NUM_PROCESSES=2 FALLMACE_PROCESS_ID=0 python train.py ...   # host 0
    FALLMACE_COORDINATOR=host0:12355 FALLMACE_NUM_PROCESSES=2 FALLMACE_PROCESS_ID=1 python train.py ...   # host 1

Every process runs the same program on the same config; training is sharded
over the devices of all processes (``sharding.global_mesh``), the DP planner and
the MJX sweeps over each process's own devices. Only process 0 writes logs,
checkpoints and outputs (``training.is_writer``). Unset (or a process count of
1), nothing is initialised and a run is an ordinary single-process run.
"""

from __future__ import annotations

import os

COORDINATOR = "FALLMACE_COORDINATOR"
NUM_PROCESSES = "FALLMACE_NUM_PROCESSES"
PROCESS_ID = "FALLMACE_PROCESS_ID"


def settings_from_env(environ=None) -> tuple[str, int, int] | None:
    """(coordinator address, number of processes, this process's id) from the environment; None for one process.

    Raises ValueError naming the variable when a setting is missing or out of range.
    """
    env = os.environ if environ is None else environ
    raw = env.get(NUM_PROCESSES, "").strip()
    if not raw:
        return None
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"{NUM_PROCESSES} must be an integer >= 1; got {raw!r}") from None
    if n < 1:
        raise ValueError(f"{NUM_PROCESSES} must be an integer >= 1; got {n}")
    if n == 1:
        return None
    address = env.get(COORDINATOR, "").strip()
    if ":" not in address:
        raise ValueError(f"{COORDINATOR} must be host:port of process 0 (needed with {NUM_PROCESSES}={n}); got {address!r}")
    try:
        pid = int(env.get(PROCESS_ID, ""))
    except ValueError:
        raise ValueError(f"{PROCESS_ID} must be an integer in [0, {n - 1}]; got {env.get(PROCESS_ID)!r}") from None
    if not 0 <= pid < n:
        raise ValueError(f"{PROCESS_ID} must be an integer in [0, {n - 1}]; got {pid}")
    return address, n, pid


def initialize_from_env(environ=None) -> bool:
    """Join the ``jax.distributed`` run the environment describes (before any JAX computation); False if none."""
    settings = settings_from_env(environ)
    if settings is None:
        return False
    import jax

    address, n, pid = settings
    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU processes talk through gloo
    jax.distributed.initialize(coordinator_address=address, num_processes=n, process_id=pid)
    return True
