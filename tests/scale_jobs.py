"""The scale tests' subprocesses, started in the background (``conftest``: the sharded worker when the tests are
collected, the two training processes once the tiny run has cached its tables), so that their compilation overlaps
the rest of the suite; the tests wait for them."""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
TINY = ["--preset", "quick", "--learner.iterations", "4", "--learner.eval-every", "2", "--learner.eval-states", "10",
        "--learner.checkpoint-every", "3", "--n-tuples", "100", "--n-test", "20", "--no-progress",
        "--learner.actor-gain", "1.0", "--action-filter.refine-window", "0.0"]
"""conftest.tiny_run's settings: the 2-seed run's first seed is compared with it. The plain squash and no query
refinement (the paper's network and query): four iterations of fine-tuning in MJX lower the impulse of this
run's greedy falls (tests/test_finetune.py), not of the refined query's; tests/test_refine.py covers the
refinement."""


class Job:
    """Subprocesses with their output files."""

    def __init__(self, workdir: pathlib.Path, commands: list[tuple[list[str], dict]]):
        self.workdir = workdir
        self.logs = [workdir / f"log{i}.txt" for i in range(len(commands))]
        self.procs = []
        for (cmd, env), log in zip(commands, self.logs):
            with log.open("w") as f:
                self.procs.append(subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT))

    def wait(self, timeout: float = 1200) -> list[tuple[int | None, str]]:
        """(return code, output) of each process once all have ended; on the first failure or past ``timeout``
        seconds the others are killed (a lone jax.distributed process would wait for its peer)."""
        deadline = time.monotonic() + timeout
        while any(p.poll() is None for p in self.procs) and time.monotonic() < deadline:
            if any(p.poll() not in (None, 0) for p in self.procs):
                break
            time.sleep(0.5)
        self.kill()
        return [(p.wait(), log.read_text()) for p, log in zip(self.procs, self.logs)]

    def kill(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()


def env_with(**extra) -> dict:
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".cache" / "jax"))
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.update(extra)
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_sharded(workdir: pathlib.Path) -> Job:
    """``sharded_worker.py`` with two forced host devices."""
    workdir.mkdir(parents=True)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    cmd = [sys.executable, str(ROOT / "tests" / "sharded_worker.py"), str(workdir / "cache")]
    return Job(workdir, [(cmd, env_with(XLA_FLAGS=flags))])


def start_distributed(workdir: pathlib.Path, cache_dir: pathlib.Path) -> Job:
    """Two ``jax.distributed`` CPU processes training one tiny 2-seed run, each told its own --out-dir; ``cache_dir``
    holds the quick preset's tables already (``conftest.tiny_run`` starts this job)."""
    workdir.mkdir(parents=True)
    port = free_port()
    commands = []
    for pid in range(2):
        env = env_with(FALLMACE_COORDINATOR=f"127.0.0.1:{port}", FALLMACE_NUM_PROCESSES="2", FALLMACE_PROCESS_ID=str(pid))
        cmd = [sys.executable, str(ROOT / "train.py"), *TINY, "--run-name", "dist", "--seeds", "2",
               "--cache-dir", str(cache_dir), "--out-dir", str(workdir / f"p{pid}")]
        commands.append((cmd, env))
    return Job(workdir, commands)


SHARDED = "test_sharded_runs_equal_unsharded"
DISTRIBUTED = "test_two_processes_train_one_run_with_seeds"
