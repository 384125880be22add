"""The suite's two tiers: the fast default (``python -m pytest -q``) and ``slow`` (``python -m pytest -m slow``).

A test is slow when it trains, searches or rolls MJX out for long. It lands in the slow tier by itself when it
requests, directly or through another fixture, a fixture declared with ``slow_fixture`` (a tiny training run, a
compiled MJX trainer, an evaluated run, a multi-process job); a slow test that requests none carries
``@pytest.mark.slow``. ``conftest.pytest_collection_modifyitems`` applies the marks; ``pyproject.toml``'s
``addopts`` deselects the slow tier unless ``-m`` says otherwise (``-m "slow or not slow"`` runs both).
"""

from __future__ import annotations

import os
import pathlib

import pytest

SLOW_FIXTURES: set[str] = set()
"""Names of the fixtures whose requesters are slow."""


def slow_fixture(fn=None, **kwargs):
    """``pytest.fixture(**kwargs)`` that puts every test requesting it, however indirectly, in the slow tier."""

    def wrap(f):
        SLOW_FIXTURES.add(kwargs.get("name", f.__name__))
        return pytest.fixture(**kwargs)(f)

    return wrap(fn) if fn is not None else wrap


def mark_slow(items) -> int:
    """Mark with ``slow`` every collected test whose fixture closure holds a slow fixture; returns how many were
    marked so."""
    n = 0
    for item in items:
        if SLOW_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
            n += 1
    return n


TEST_CACHE = (pathlib.Path(os.environ["FALLMACE_CACHE"]) if os.environ.get("FALLMACE_CACHE")
              else pathlib.Path(__file__).resolve().parent.parent / ".cache") / "tests"
"""What the tests build once and share between their processes and tiers: ``$FALLMACE_CACHE/tests``, else the
checkout's ``.cache/tests`` (next to the compilation cache ``conftest`` sets up). Deleting it costs only time."""


def source_digest() -> str:
    """A digest of what a cached test product depends on: every file of the package and the top-level scripts, the
    versions of the numerical libraries, and the CPU's instruction set (XLA compiles for the host it runs on)."""
    import hashlib
    import importlib.metadata
    import platform

    root = pathlib.Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    files = sorted(p for p in (root / "fallmace").rglob("*") if p.is_file() and "__pycache__" not in p.parts)
    for path in [*files, *sorted(root.glob("*.py")), pathlib.Path(__file__).with_name("scale_jobs.py")]:
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    for dist in ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx"):
        h.update(f"{dist}={importlib.metadata.version(dist)}".encode())
    cpu = pathlib.Path("/proc/cpuinfo")
    flags = next((line for line in cpu.read_text().splitlines() if line.startswith("flags")), "") if cpu.exists() else ""
    h.update(f"{platform.machine()} {flags}".encode())
    return h.hexdigest()[:16]


def shared_build(name: str, settings: list[str], build) -> pathlib.Path:
    """The directory ``TEST_CACHE/name-<key>`` (key: ``settings`` and ``source_digest``) after ``build(directory)``
    has filled it once: the first process to ask builds it while the others wait on a file lock, later ones find it
    done. A build that fails or is killed leaves no finished directory behind."""
    import fcntl
    import hashlib
    import shutil

    key = hashlib.sha256(("\0".join(settings) + source_digest()).encode()).hexdigest()[:16]
    TEST_CACHE.mkdir(parents=True, exist_ok=True)
    final, done = TEST_CACHE / f"{name}-{key}", TEST_CACHE / f"{name}-{key}" / ".done"
    with open(TEST_CACHE / f"{name}-{key}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, or when the process dies
        if not done.is_file():
            shutil.rmtree(final, ignore_errors=True)
            final.mkdir()
            build(final)
            done.touch()
    return final
