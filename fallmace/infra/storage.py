"""Atomic file writes: a crash never leaves a half-written file under the final name."""

from __future__ import annotations

import os
import pathlib
import tempfile


def atomic_write(path: pathlib.Path, write) -> None:
    """Call ``write(binary_file)`` on a temporary file beside ``path``, then rename it over ``path``."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_savez(path: pathlib.Path, **arrays) -> None:
    """``numpy.savez_compressed`` written atomically."""
    import numpy as np

    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def read_cache(path: pathlib.Path, key: str, what: str) -> dict | None:
    """The arrays of a cache file written with ``atomic_savez(path, key=key, ...)``; None if absent or stale.

    An unreadable file is reported with a warning and treated as absent (it is rebuilt).
    """
    import warnings

    import numpy as np

    if not pathlib.Path(path).is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            return {k: z[k] for k in z.files if k != "key"}
    except Exception as e:  # corrupt, truncated or foreign file
        warnings.warn(f"ignoring unreadable {what} cache {path}: {e}", stacklevel=3)
        return None
