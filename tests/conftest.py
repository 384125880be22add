"""Shared fixtures: the BioloidGP spec, its tables (built once into a per-session cache) and model."""

import os
import pathlib

import pytest

from fallmace.runtime import enable_compilation_cache

ROOT = pathlib.Path(__file__).resolve().parent.parent
enable_compilation_cache(os.environ.get("JAX_COMPILATION_CACHE_DIR") or ROOT / ".cache" / "jax")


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
