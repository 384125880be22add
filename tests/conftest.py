"""Shared fixtures: the BioloidGP spec, its kinematic tables (built once into a per-session cache) and abstract model,
the pieces the unit tests test one by one; and ``tiny_run``, a train.py run (wired by ``fallmace.experiment``).
Tests and workers that need the wired pieces build them with ``fallmace.experiment.build_experiment`` or ``load_run``."""

import pathlib

import pytest
from tiers import TEST_CACHE, mark_slow, shared_build, slow_fixture

from fallmace.infra.runtime import prepare_mjx_process, release_compiled_code

ROOT = pathlib.Path(__file__).resolve().parent.parent
prepare_mjx_process(ROOT / ".cache" / "jax")  # $JAX_COMPILATION_CACHE_DIR first; XLA's CPU pool at one thread (docs/rl.md)


def _in_worker(config) -> bool:
    """Whether this process is one of pytest-xdist's workers (the suite then runs in several processes)."""
    return hasattr(config, "workerinput")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """The tiers (``tiers.py``): mark the slow tests before ``-m`` selects among them."""
    mark_slow(items)


def pytest_collection_finish(session):
    """Start the scale tests' subprocesses now, if they are selected: they compile while the other tests run. Under
    pytest-xdist every worker collects every test, so the jobs start with their tests instead (``scale_job``), in the
    one worker that runs each."""
    import tempfile

    import scale_jobs

    names = {item.name for item in session.items}
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="fallmace-scale-"))
    early = scale_jobs.SHARDED in names and not _in_worker(session.config)
    jobs = {scale_jobs.SHARDED: scale_jobs.start_sharded(tmp / scale_jobs.SHARDED)} if early else {}
    session.config.scale_jobs = (tmp, jobs)
    session.config.scale_selected = names if not _in_worker(session.config) else set()


def pytest_unconfigure(config):
    import shutil

    tmp, jobs = getattr(config, "scale_jobs", (None, {}))
    for job in jobs.values():
        job.kill()
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="class", autouse=True)
def release_compiled_code_after_each_class(request):
    """As ``release_compiled_code_after_each_module``, after each test class too: test_lifecycle's classes each
    compile a whole trainer (30,000 mappings for three of them in one process)."""
    yield
    if request.cls is not None:
        release_compiled_code()


@pytest.fixture(scope="module", autouse=True)
def release_compiled_code_after_each_module(request):
    """Drop JAX's compiled programs after each test module. On the CPU every compiled kernel is a few memory
    mappings of its own (one MJX program: about 670 kernels, 2,000 mappings), freed only with its executable; the
    suite in one process would pass Linux's default limit of 65,530 mappings (``vm.max_map_count``), past which
    XLA's next mapping fails and the process dies (docs/rl.md, "The test process's crashes"). What a later module
    needs again is read back from the persistent cache. The largest count seen is in the summary."""
    yield
    maps = pathlib.Path("/proc/self/maps")
    if maps.exists():
        request.config.mapping_counts.append((len(maps.read_text().splitlines()), request.module.__name__))
    release_compiled_code()


def pytest_configure(config):
    config.mapping_counts = []


def pytest_sessionfinish(session):
    if _in_worker(session.config):  # reported to the controlling process (pytest_testnodedown)
        session.config.workeroutput["mapping_counts"] = session.config.mapping_counts


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    node.config.mapping_counts.extend(tuple(c) for c in getattr(node, "workeroutput", {}).get("mapping_counts", []))


def pytest_terminal_summary(terminalreporter, config):
    if config.mapping_counts:
        count, module = max(config.mapping_counts)
        terminalreporter.write_line(f"memory mappings at a module's end: at most {count} ({module}; the limit is "
                                    f"vm.max_map_count, 65,530 by default)")


@slow_fixture
def scale_job(request):
    """The background job of the requesting test, started early (``pytest_collection_finish``, ``tiny_run``) or, in a
    pytest-xdist worker, now."""
    import scale_jobs

    tmp, jobs = request.config.scale_jobs
    name = request.node.name
    if name not in jobs:
        if name == scale_jobs.SHARDED:
            jobs[name] = scale_jobs.start_sharded(tmp / name)
        else:
            request.getfixturevalue("tiny_run")  # the quick preset's tables, cached
            jobs[name] = scale_jobs.start_distributed(tmp / name, request.getfixturevalue("table_cache"))
    return jobs[name]


@pytest.fixture(scope="session")
def spec():
    from fallmace.model.robot import load_robot

    return load_robot("bioloidgp")


@pytest.fixture(scope="session")
def table_cache():
    """The tests' cache of derived tables, shared by every worker process and both tiers (``tiers.TEST_CACHE``): the
    tables are keyed by the numbers they derive from, so a stale one is never read (``model.feasibility``)."""
    TEST_CACHE.mkdir(parents=True, exist_ok=True)
    return TEST_CACHE / "tables"


@pytest.fixture(scope="session")
def tables(spec, table_cache):
    from fallmace.model.feasibility import load_tables

    return load_tables(spec, cache_dir=table_cache)


@pytest.fixture(scope="session")
def model(spec, tables):
    from fallmace.model.abstract import make_model

    return make_model(spec, tables)


@pytest.fixture(scope="session")
def untrained_policy(spec, model, tmp_path_factory):
    """The numpy ``Policy`` export of an untrained MACE network (key 3): it chooses badly often."""
    import jax
    import numpy as np

    from fallmace.deploy.policy import Policy
    from fallmace.learning import mace
    from fallmace.learning.checkpoint import export_policy

    net = mace.make_mace(model, spec.n_experts)
    path = tmp_path_factory.mktemp("untrained_policy") / "policy.npz"
    export_policy(path, jax.tree.map(np.asarray, net.init(jax.random.key(3))), spec, model, net)
    return Policy.load(path)


@pytest.fixture(scope="session")
def scene(spec):
    """The BioloidGP's MJX scene. One object for the session: the rollouts are jitted with the scene as a static
    argument (hashed by identity), so the tests that share it share their compiled code."""
    from fallmace.body.scene import make_scene

    return make_scene(spec)


@pytest.fixture(scope="session")
def kin(scene):
    """The stopper-triangle IK's static pieces of ``scene``."""
    from fallmace.body import ik

    return ik.make_kinematics(scene)


@slow_fixture(scope="session")
def tiny_run(tmp_path_factory, table_cache, request):
    """A 4-iteration train.py run on the quick preset: (run directory, its parent), shared by the training and eval
    tests. Trained once per source tree and machine (``tiers.shared_build``: every worker process and both tiers take
    it from the tests' cache, keyed by the package's source and the settings), each session gets its own copy. Once
    it has cached the quick preset's tables, the two-process scale test's job starts on them."""
    import shutil

    import scale_jobs

    import train

    def build(out):
        args = [*scale_jobs.TINY, "--out-dir", str(out), "--run-name", "full", "--cache-dir", str(table_cache)]
        train.main(train.parse_cli(args))

    cached = shared_build("tiny_run", [*scale_jobs.TINY, str(table_cache)], build)
    out = tmp_path_factory.mktemp("runs")
    run_dir = pathlib.Path(shutil.copytree(cached / "full", out / "full"))
    if scale_jobs.DISTRIBUTED in getattr(request.config, "scale_selected", ()):
        tmp, jobs = request.config.scale_jobs
        jobs[scale_jobs.DISTRIBUTED] = scale_jobs.start_distributed(tmp / scale_jobs.DISTRIBUTED, table_cache)
    return run_dir, out
