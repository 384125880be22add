"""Process-level JAX settings, applied only by entry points and tests (never at import)."""

from __future__ import annotations

import os
import pathlib


def enable_compilation_cache(path: str | os.PathLike | None = None) -> pathlib.Path:
    """Turn on JAX's persistent compilation cache (``$JAX_COMPILATION_CACHE_DIR`` or ``path``)."""
    import jax

    target = pathlib.Path(os.environ.get("JAX_COMPILATION_CACHE_DIR") or path
                          or pathlib.Path.home() / ".cache" / "fallmace" / "jax")
    target.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(target))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return target
