"""Files: atomic writes (a crash never leaves a half-written file under the final name), cache files and their root,
exclusive directory locks."""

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


def atomic_write_text(path: pathlib.Path, text: str) -> None:
    """``text`` into ``path`` (UTF-8) through ``atomic_write``: a reader never sees half a file."""
    atomic_write(path, lambda f: f.write(text.encode()))


def cache_root() -> pathlib.Path:
    """The one root of everything derived (kinematic and DP tables; JAX's compiled code under ``jax/``):
    ``$FALLMACE_CACHE`` if set, else ``$XDG_CACHE_HOME/fallmace`` (``~/.cache/fallmace``)."""
    if os.environ.get("FALLMACE_CACHE"):
        return pathlib.Path(os.environ["FALLMACE_CACHE"])
    return pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache") / "fallmace"


LOCK_FILE = ".lock"


class DirectoryInUse(RuntimeError):
    """Another live process holds the directory's lock."""


class DirectoryLock:
    """An exclusive claim of a directory by this process: ``LOCK_FILE`` inside it, ``flock``-ed and holding the
    holder's pid, host and start time. The kernel drops the lock when its process dies (even by SIGKILL), so a lock
    file left by a dead process is taken over (``took_over`` names its holder); a live holder is refused with
    ``DirectoryInUse`` naming the directory and the holder. ``release`` removes the file."""

    def __init__(self, directory: pathlib.Path):
        import fcntl
        import json
        import socket
        import time

        self.directory = pathlib.Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / LOCK_FILE
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise DirectoryInUse(f"{self.directory} is in use by {_describe(holder)}; wait for it to finish or "
                                     f"name another directory") from None
            if _same_file(fd, self.path):  # not a file that its holder unlinked meanwhile
                break
            os.close(fd)
        self._fd = fd
        previous = _read_holder(fd)
        self.took_over = _describe(previous) if previous else None
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
        os.fsync(fd)

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _read_holder(fd: int) -> dict | None:
    import json

    try:
        data = json.loads(os.pread(fd, 4096, 0).decode() or "null")
        return data if isinstance(data, dict) else None
    except (OSError, ValueError):
        return {"pid": "?", "host": "?"}


def _describe(holder: dict | None) -> str:
    if not holder:
        return "another process"
    return f"process {holder.get('pid', '?')} on {holder.get('host', '?')} (since {holder.get('since', '?')})"


def _same_file(fd: int, path: pathlib.Path) -> bool:
    try:
        a, b = os.fstat(fd), os.stat(path)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def claim_directory(directory: pathlib.Path, log=print) -> DirectoryLock:
    """``DirectoryLock(directory)``, saying when it takes over a dead holder's lock, then the leftover ``.tmp`` files of
    killed writes removed (each said): how an entry point claims its run directory."""
    lock = DirectoryLock(directory)
    if lock.took_over:
        log(f"{directory}: taking over the lock of {lock.took_over}, which is no longer running")
    for tmp in remove_temporaries(directory):
        log(f"removed {tmp}, left by a write that was killed")
    return lock


def remove_temporaries(directory: pathlib.Path) -> list[pathlib.Path]:
    """Delete the ``*.tmp`` files that ``atomic_write`` left in ``directory`` when killed mid-write; call it only while
    holding the directory's lock (no other writer). Returns the files removed."""
    removed = sorted(pathlib.Path(directory).glob("*.tmp"))
    for p in removed:
        p.unlink(missing_ok=True)
    return removed
