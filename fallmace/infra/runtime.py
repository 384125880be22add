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
