"""Shared fixtures: the BioloidGP spec, its tables (built once into a per-session cache) and model."""

import os
import pathlib

import pytest

from fallmace.runtime import enable_compilation_cache

ROOT = pathlib.Path(__file__).resolve().parent.parent
enable_compilation_cache(os.environ.get("JAX_COMPILATION_CACHE_DIR") or ROOT / ".cache" / "jax")


def pytest_collection_finish(session):
    """Start the scale tests' subprocesses now, if they are selected: they compile while the other tests run."""
    import tempfile

    import scale_jobs

    names = {item.name for item in session.items}
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="fallmace-scale-"))
    session.config.scale_jobs = (tmp, {n: start(tmp / n) for n, start in scale_jobs.STARTERS.items() if n in names})


def pytest_unconfigure(config):
    import shutil

    tmp, jobs = getattr(config, "scale_jobs", (None, {}))
    for job in jobs.values():
        job.kill()
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture
def scale_job(request):
    """The background job of the requesting test (``scale_jobs.STARTERS``)."""
    return request.config.scale_jobs[1][request.node.name]


@pytest.fixture(scope="session")
def spec():
    from fallmace.robot import load_robot

    return load_robot("bioloidgp")


@pytest.fixture(scope="session")
def table_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("tables")


@pytest.fixture(scope="session")
def tables(spec, table_cache):
    from fallmace.feasibility import load_tables

    return load_tables(spec, cache_dir=table_cache)


@pytest.fixture(scope="session")
def model(spec, tables):
    from fallmace.abstract import make_model

    return make_model(spec, tables)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, table_cache):
    """A 4-iteration train.py run on the quick preset: (run directory, its parent), shared by the training and eval tests."""
    import train

    out = tmp_path_factory.mktemp("runs")
    args = ["--preset", "quick", "--out-dir", str(out), "--run-name", "full", "--cache-dir", str(table_cache),
            "--learner.iterations", "4", "--learner.eval-every", "2", "--learner.eval-states", "10",
            "--learner.checkpoint-every", "3", "--n-tuples", "100", "--n-test", "20", "--no-progress"]
    return train.main(train.parse_cli(args)), out
