"""Process-level JAX settings, applied only by entry points and tests (never at import)."""

from __future__ import annotations

import os
import pathlib

from fallmace.infra.storage import cache_root


def compilation_cache_dir(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Where JAX's compiled code is cached: ``$JAX_COMPILATION_CACHE_DIR`` (JAX's own variable) if set, else ``path``,
    else ``jax/`` under the cache root (``$FALLMACE_CACHE`` or ``~/.cache/fallmace``; ``storage.cache_root``)."""
    return pathlib.Path(os.environ.get("JAX_COMPILATION_CACHE_DIR") or path or cache_root() / "jax")


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache in ``compilation_cache_dir(path)``; returns that directory."""
    import jax

    target = compilation_cache_dir(path)
    target.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(target))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return target


GPU_COMMAND_BUFFERS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
"""The XLA flag that records whole while loops and conditionals into CUDA graphs: a loop's iterations then run on
the GPU without a launch and a copy of its predicate to the host each (the abstract model's free phase and the
minibatch updates are such loops; BENCHMARKS.md, "The GPU's iteration"). Ignored on a CPU."""


def enable_gpu_command_buffers() -> bool:
    """Add ``GPU_COMMAND_BUFFERS`` to ``$XLA_FLAGS``, unless it names the flag already (the user's choice) or the
    backends have started (XLA reads the variable once, then); returns whether it was added. The arithmetic is
    unchanged: the same kernels, launched from a graph. Call it before the first JAX computation."""
    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_enable_command_buffer" in flags or xla_bridge.backends_are_initialized():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {GPU_COMMAND_BUFFERS}".strip()
    return True


LAPACK_INLINE_JAXLIB = (0, 11)
"""The first jaxlib line whose batched LAPACK kernels run each batch inline instead of splitting it over XLA's CPU
thread pool (docs/rl.md, "The CPU deadlock")."""


def lapack_splits_batches() -> bool:
    """Whether this jaxlib splits batched LAPACK kernels over XLA's CPU pool (older than ``LAPACK_INLINE_JAXLIB``)."""
    import jaxlib

    return tuple(int(p) for p in jaxlib.__version__.split(".")[:2]) < LAPACK_INLINE_JAXLIB


def start_backends() -> bool:
    """Start JAX's backends with XLA's CPU thread pool at one thread where jaxlib's batched LAPACK kernels would
    otherwise deadlock it; returns True where it did so.

    jaxlib before 0.11 splits a batched Cholesky factorisation over that pool and waits for the pieces. MJX's step
    has two independent factorisations that XLA runs at once, and with a pool of two or more threads each can hold a
    thread while waiting for pieces that only the other's thread could run: the process stops, at 0% CPU (every
    batched MJX call of 256 falls on a 2-core CPU did, at its first call). The pool is sized from the process's CPU
    affinity when the CPU client starts, so the affinity is narrowed to one core for that moment and restored at
    once: compilation keeps its threads, the pool has one, and each factorisation runs inline. A no-op (False) where
    the backends have already started or jaxlib is newer. Call it before the first JAX computation."""
    import jax
    from jax._src import xla_bridge

    if not lapack_splits_batches() or xla_bridge.backends_are_initialized() or not hasattr(os, "sched_setaffinity"):
        return False
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})
    try:
        jax.devices()
    finally:
        os.sched_setaffinity(0, cores)
    return True


def prepare_mjx_process(path: str | os.PathLike | None = None) -> pathlib.Path:
    """The process-level JAX settings of an entry point that steps MJX batches: the persistent compilation cache
    (``enable_compilation_cache(path)``, whose directory it returns), then ``start_backends``. Call it before the
    first JAX computation."""
    target = enable_compilation_cache(path)
    start_backends()
    return target


def release_compiled_code() -> None:
    """Drop this process's compiled JAX programs (read back from the persistent cache if needed again). On the CPU
    each compiled kernel holds memory mappings of its own until its executable is freed (one MJX program about
    2,000); a long evaluation that compiles many controllers' rollouts would otherwise pass Linux's default limit
    of 65,530 (``vm.max_map_count``), where XLA's next mapping fails and the process dies (docs/rl.md, "The test
    process's crashes"). Call it between stages that share no compiled program."""
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


def machine_memory() -> tuple[int, int]:
    """(host, device) memory of this process (bytes): the host's physical memory, or its cgroup limit where lower, and
    the first local JAX device's memory limit (the host's where the device reports none, as on the CPU)."""
    import jax

    host = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        limit = pathlib.Path("/sys/fs/cgroup/memory.max").read_text().strip()
        host = min(host, int(limit)) if limit.isdigit() else host
    except OSError:
        pass
    stats = jax.local_devices()[0].memory_stats() or {}
    return host, int(stats.get("bytes_limit") or host)
