"""Run directories under faults: one writer at a time, SIGINT and SIGKILL then resume (each iteration logged once,
the final files equal to an uninterrupted run's), damaged checkpoints, resume flags, feasibility checks before any
heavy work, file errors that name the file, the one cache root."""

import json
import os
import pathlib
import signal
import subprocess
import sys

import numpy as np
import pytest
import scale_jobs

import train
from fallmace.config import DPConfig, LearnerConfig, TableConfig, TrainConfig
from fallmace.infra.storage import DirectoryInUse, DirectoryLock
from fallmace.learning import learner, training

HERE = pathlib.Path(__file__).resolve().parent


def tiny(out, cache, name, *extra):
    return train.parse_cli([*scale_jobs.TINY, "--out-dir", str(out), "--run-name", name, "--cache-dir", str(cache), *extra])


def resume(run_dir, cache, *extra):
    return train.main(train.parse_cli(["--resume", str(run_dir), "--cache-dir", str(cache), "--no-progress", *extra]))


def rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files if k not in ("__meta__", "__meta_json__", "meta")}


def assert_same_run(run_dir, full_dir):
    """Each iteration logged exactly once, every row and the final checkpoint and policy equal to the uninterrupted
    run's."""
    got, want = rows(run_dir), rows(full_dir)
    assert [r["iteration"] for r in got] == [r["iteration"] for r in want] == [1, 2, 3, 4]
    for a, b in zip(got, want, strict=True):
        assert a == pytest.approx(b, rel=1e-6), a["iteration"]
    for name in ("checkpoint.npz", "policy.npz"):
        a, b = arrays(run_dir / name), arrays(full_dir / name)
        assert a.keys() == b.keys(), name
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{name} {k}")
    assert not list(run_dir.glob("*.tmp")) and not (run_dir / ".lock").exists()


def with_step_hook(monkeypatch, hook):
    """``learner.make_iteration`` whose step calls ``hook(iteration)`` after each real step (as the state reaches
    ``iteration``), as a signal arriving while a step computes."""
    real = learner.make_iteration

    def make(*args, **kwargs):
        step = real(*args, **kwargs)

        def wrapped(state, key):
            reached = int(state.iteration) + 1  # read before the step consumes (donates) the state
            out = step(state, key)
            hook(reached)
            return out

        return wrapped

    monkeypatch.setattr(learner, "make_iteration", make)


def snapshot(run_dir):
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(run_dir.iterdir())}


def test_a_second_writer_is_refused_and_touches_nothing(tiny_run, table_cache, monkeypatch, tmp_path):
    """While a run trains, a second train.py with the same --run-name is refused with the directory and the holder;
    the first run's files are untouched and it finishes as an uninterrupted run."""
    full_dir, _ = tiny_run
    run_dir = tmp_path / "shared"
    refusals = []

    def second_writer(iteration):
        if iteration == 2:
            before = snapshot(run_dir)
            with pytest.raises(SystemExit) as e:
                train.main(tiny(tmp_path, table_cache, "shared"))
            refusals.append(str(e.value))
            assert snapshot(run_dir) == before

    with_step_hook(monkeypatch, second_writer)
    train.main(tiny(tmp_path, table_cache, "shared"))
    assert len(refusals) == 1
    assert str(run_dir) in refusals[0] and f"process {os.getpid()}" in refusals[0], refusals[0]
    assert_same_run(run_dir, full_dir)


def test_lock_of_a_live_process_refused_of_a_dead_one_taken_over(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", "import sys; from fallmace.infra.storage import DirectoryLock; "
                               f"lock = DirectoryLock({str(tmp_path)!r}); print('held', flush=True); sys.stdin.read()"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=scale_jobs.env_with())
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(DirectoryInUse, match=rf"{tmp_path} is in use by process {holder.pid} on "):
            DirectoryLock(tmp_path)
    finally:
        holder.kill()
        holder.wait()
    assert (tmp_path / ".lock").exists()  # SIGKILL left the file; the kernel dropped the lock
    with DirectoryLock(tmp_path) as lock:
        assert lock.took_over is not None and f"process {holder.pid} " in lock.took_over
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    assert not (tmp_path / ".lock").exists()


@pytest.fixture
def default_sigint():
    """Python's own Ctrl-C handler while the test runs, as in a fresh train.py process (the whole suite's earlier
    tests import libraries that may replace it, and ``infra.loop.DeferredInterrupt`` then stands aside)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("at", [2, 3], ids=["between-checkpoints", "at-a-checkpoint"])
def test_sigint_then_resume_equals_uninterrupted(tiny_run, table_cache, monkeypatch, tmp_path, at, capsys,
                                                 default_sigint):
    """A real SIGINT while iteration ``at`` computes (checkpoints every 3): the iteration finishes and is logged, the
    checkpoint is its state; the resume logs the rest once; train_s sums both parts."""
    full_dir, _ = tiny_run
    with_step_hook(monkeypatch, lambda it: os.kill(os.getpid(), signal.SIGINT) if it == at else None)
    with pytest.raises(KeyboardInterrupt):
        train.main(tiny(tmp_path, table_cache, "cut"))
    cut = tmp_path / "cut"
    assert [r["iteration"] for r in rows(cut)] == list(range(1, at + 1))
    assert training.saved_iteration(cut) == at
    first_s = json.loads(str(np.load(cut / "checkpoint.npz")["__meta__"]))["extra"]["train_s"]
    monkeypatch.undo()
    resume(cut, table_cache)
    assert_same_run(cut, full_dir)
    assert json.loads((cut / "summary.json").read_text())["train_s"] > first_s > 0


def killed(tmp_path, cache, name, mode, n, *flags):
    p = subprocess.run([sys.executable, str(HERE / "kill_worker.py"), str(tmp_path), str(cache), name, mode, str(n), *flags],
                       env=scale_jobs.env_with(), capture_output=True, text=True, timeout=600)
    assert p.returncode == -signal.SIGKILL, p.stdout + p.stderr
    return tmp_path / name


@pytest.mark.parametrize("at", [3, 2], ids=["between-checkpoints", "at-a-checkpoint"])
def test_sigkill_then_resume_equals_uninterrupted(tiny_run, table_cache, tmp_path, at, capsys):
    """SIGKILL with the state at iteration ``at`` (checkpoints every 2): rows after the checkpoint are dropped and
    computed again, once; the dead process's lock is taken over with a message."""
    full_dir, _ = tiny_run
    run_dir = killed(tmp_path, table_cache, "kill", "step", at, "--learner.checkpoint-every", "2")
    assert [r["iteration"] for r in rows(run_dir)] == list(range(1, at + 1)) and (run_dir / ".lock").exists()
    resume(run_dir, table_cache)
    assert "taking over the lock of process" in capsys.readouterr().out
    assert_same_run(run_dir, full_dir)


def test_sigkill_before_the_first_checkpoint_then_rerun(tiny_run, table_cache, tmp_path, capsys):
    """A run killed before its first checkpoint: --resume says so; the same command again starts afresh and logs each
    iteration once."""
    full_dir, _ = tiny_run
    run_dir = killed(tmp_path, table_cache, "early", "step", 2)
    with pytest.raises(SystemExit, match="holds no checkpoint .* stopped before its first one"):
        resume(run_dir, table_cache)
    train.main(tiny(tmp_path, table_cache, "early"))
    assert_same_run(run_dir, full_dir)


def test_sigkill_while_writing_a_checkpoint_falls_back_to_the_previous(tiny_run, table_cache, tmp_path, capsys):
    """Killed halfway through the checkpoint of iteration 4 (after the one of 2 became checkpoint.prev.npz): the
    resume removes the temporary file and resumes from the previous checkpoint, saying both."""
    full_dir, _ = tiny_run
    run_dir = killed(tmp_path, table_cache, "torn", "checkpoint", 4, "--learner.checkpoint-every", "2")
    assert list(run_dir.glob("*.tmp")) and not (run_dir / "checkpoint.npz").exists()
    resume(run_dir, table_cache)
    out = capsys.readouterr().out
    assert "removed" in out and ".tmp" in out and "resuming from the previous checkpoint" in out
    assert_same_run(run_dir, full_dir)


def test_damaged_newest_checkpoint_falls_back_with_a_message(tmp_path):
    """``RunDirectory.load``: a damaged newest checkpoint is passed over for the previous one (said, and the previous
    becomes the newest); one of another configuration is refused, not passed over."""
    import dataclasses

    import jax.numpy as jnp

    from fallmace.infra.checkpoint import CheckpointError
    from fallmace.infra.run import RunDirectory, RunSpec

    @dataclasses.dataclass(frozen=True)
    class Toy:
        a: int = 1

    spec = RunSpec(kind="toy", config_cls=Toy, command="toy")
    state = {"w": jnp.zeros(3), "iteration": jnp.int32(0)}
    with RunDirectory(spec, tmp_path, Toy(), resume=False) as run:
        for it in (1, 2):
            run.save(state | {"w": jnp.full(3, float(it)), "iteration": jnp.int32(it)}, it)
    (tmp_path / "checkpoint.npz").write_bytes((tmp_path / "checkpoint.npz").read_bytes()[:300])
    said = []
    with RunDirectory(spec, tmp_path, Toy(), resume=True, log=said.append) as run:
        got, counter, _ = run.load(state)
    assert int(got["iteration"]) == 1 and float(got["w"][0]) == 1.0 and counter == 1
    assert "checkpoint.npz is unreadable or corrupt" in said[0] and "resuming from the previous checkpoint" in said[0]
    assert (tmp_path / "checkpoint.npz").is_file() and not (tmp_path / "checkpoint.prev.npz").exists()
    with pytest.raises(CheckpointError, match="another configuration .*differs in: a"):  # a mismatch is not passed over
        RunDirectory(spec, tmp_path, Toy(a=2), resume=True)


def test_resume_applies_iterations_and_refuses_other_flags(tiny_run, table_cache, tmp_path):
    import shutil

    full_dir, _ = tiny_run
    run_dir = tmp_path / "more"
    shutil.copytree(full_dir, run_dir)
    for flags, refused in ((["--learner.learning-rate", "0.5"], "--learner.learning-rate"), (["--seed", "3"], "--seed"),
                           (["--preset", "quick"], "--preset"), (["--action-filter.no-fallback"], "--action-filter.fallback")):
        with pytest.raises(SystemExit, match=rf"{refused} cannot change on a resume"):
            train.parse_cli(["--resume", str(run_dir), *flags])
    config = train.parse_cli(["--resume", str(run_dir), "--learner.iterations", "6", "--no-progress"])
    assert config.learner.iterations == 6 and config.n_tuples == 100 and not config.run.progress
    with pytest.raises(SystemExit, match="beyond LearnerConfig.iterations"):
        resume(run_dir, table_cache, "--learner.iterations", "3")
    resume(run_dir, table_cache, "--learner.iterations", "6")
    assert [r["iteration"] for r in rows(run_dir)] == [1, 2, 3, 4, 5, 6]
    assert json.loads((run_dir / "config.json").read_text())["learner"]["iterations"] == 6
    assert rows(run_dir)[:4] == rows(full_dir)


def test_feasibility_problems_name_fields_and_memory(spec):
    from fallmace.experiment import feasibility_problems

    gib = 2**30
    assert feasibility_problems(TrainConfig(), spec, 16 * gib, 16 * gib) == []
    big_tables = TrainConfig(tables=TableConfig(r_bins=1000, theta2_bins=1000))
    (p,) = feasibility_problems(big_tables, spec, 16 * gib, 16 * gib)
    assert "kinematic tables: about" in p and "host memory" in p and "TableConfig.r_bins" in p
    big_grid = TrainConfig(dp=DPConfig(n_theta1=5000, n_dtheta1=5000, n_r1=500))
    problems = feasibility_problems(big_grid, spec, 16 * gib, 16 * gib)
    assert any("DP value tables" in p and "DPConfig.n_theta1" in p for p in problems)
    big_batch = TrainConfig(dp=DPConfig(batch=100_000))
    assert any("DP search" in p and "device memory" in p for p in feasibility_problems(big_batch, spec, 16 * gib, 16 * gib))
    two = feasibility_problems(TrainConfig(learner=LearnerConfig(buffer_size=10, minibatch=32)), spec, 16 * gib, 16 * gib)
    assert len(two) == 2 and "minibatch (32) must be at most LearnerConfig.buffer_size (10)" in two[0]
    assert "buffer_size (10) must hold the TrainConfig.n_tuples (5000)" in two[1]


@pytest.mark.parametrize("flags, message", [
    (["--learner.minibatch", "1000000"], "LearnerConfig.minibatch (1000000) must be at most"),
    (["--learner.buffer-size", "10"], "LearnerConfig.buffer_size (10) must hold the TrainConfig.n_tuples (100)"),
    (["--tables.r-bins", "1000", "--tables.theta2-bins", "1000"], "the kinematic tables: about"),
])
def test_train_refuses_before_any_heavy_work(tmp_path, table_cache, monkeypatch, flags, message):
    """One line per problem, no traceback, nothing built, no run directory."""
    import fallmace.experiment
    import fallmace.infra.runtime

    monkeypatch.setattr(fallmace.experiment, "load_tables", lambda *a, **k: pytest.fail("built tables"))
    monkeypatch.setattr(fallmace.infra.runtime, "machine_memory", lambda: (16 * 2**30, 16 * 2**30))
    with pytest.raises(SystemExit) as e:
        train.main(tiny(tmp_path, table_cache, "refused", *flags))
    lines = str(e.value).splitlines()
    assert all(line.startswith("train.py: ") for line in lines) and any(message in line for line in lines), lines
    assert not (tmp_path / "refused").exists()


def test_file_errors_name_the_file(tiny_run, table_cache, tmp_path):
    """A truncated MJCF (and no orphan run directory), config.json or dp_experience.npz: one line naming the file."""
    import shutil

    from fallmace.model.robot import resolve_robot_folder
    from fallmace.planning.planner import load_experience

    full_dir, _ = tiny_run
    robot = tmp_path / "robot"
    shutil.copytree(resolve_robot_folder("bioloidgp"), robot)
    xml = next(robot.glob("*.xml"))
    xml.write_text(xml.read_text()[:3000])
    with pytest.raises(SystemExit, match=rf"train.py: {xml}: MuJoCo cannot load this MJCF"):
        train.main(tiny(tmp_path, table_cache, "orphan", "--robot", str(robot)))
    assert not (tmp_path / "orphan").exists()
    run_dir = tmp_path / "trunc"
    shutil.copytree(full_dir, run_dir)
    config = run_dir / "config.json"
    config.write_text(config.read_text()[:50])
    with pytest.raises(SystemExit, match=rf"{config}: unreadable or truncated \(JSONDecodeError"):
        train.parse_cli(["--resume", str(run_dir)])
    exp = run_dir / "dp_experience.npz"
    exp.write_bytes(exp.read_bytes()[:200])
    with pytest.raises(ValueError, match=rf"{exp}: unreadable or truncated DP experience file \(BadZipFile"):
        load_experience(exp)


def test_one_cache_root(monkeypatch, tmp_path):
    from fallmace.infra.runtime import compilation_cache_dir
    from fallmace.infra.storage import cache_root

    monkeypatch.setenv("FALLMACE_CACHE", str(tmp_path))
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    assert cache_root() == tmp_path and compilation_cache_dir() == tmp_path / "jax"
    monkeypatch.delenv("FALLMACE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compilation_cache_dir() == tmp_path / "xdg" / "fallmace" / "jax"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "own"))  # JAX's own variable still wins
    assert compilation_cache_dir() == tmp_path / "own"


def test_metrics_rows_past_the_checkpoint_are_dropped_on_resume(tmp_path):
    """``infra.run.truncate_metrics`` (every trainer's resume): a metrics row appended
    after the last checkpoint (a crash between the two writes) is dropped, so the iteration done again is logged
    once; the rest stay byte for byte."""
    from fallmace.infra.run import truncate_metrics

    path = tmp_path / "metrics.jsonl"
    rows = [json.dumps({"iteration": i, "cost": 1.0 / i}) for i in (1, 2, 3)]
    path.write_text("".join(r + "\n" for r in rows))
    assert truncate_metrics(path, 3) == [1, 2, 3] and path.read_text() == "".join(r + "\n" for r in rows)
    assert truncate_metrics(path, 2) == [1, 2]
    assert path.read_text() == rows[0] + "\n" + rows[1] + "\n" and not list(tmp_path.glob("*.tmp"))
    assert truncate_metrics(tmp_path / "none.jsonl", 2) == []
