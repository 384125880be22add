"""The run lifecycle (``fallmace.infra.run``): each rule is one test method of ``Rules``, run against every trainer
(MACE, fine-tuning, PPO, the reflex search) by the class of that trainer.

The rules that need no training are fast; the two that need a trained run (an interrupted run resumes to the
uninterrupted one's result; a damaged or foreign checkpoint is refused with nothing overwritten) share one reference
run per trainer (``reference``, the slow tier). Each trainer's class is scheduled on a worker of its own
(``--dist loadscope`` groups tests by class)."""

from __future__ import annotations

import abc
import dataclasses
import importlib
import json
import os
import pathlib
import re
import shutil
import signal

import numpy as np
import pytest
import scale_jobs
from tiers import slow_fixture

from fallmace.config import RunConfig
from fallmace.infra.checkpoint import CheckpointError, CorruptCheckpoint
from fallmace.infra.loop import TrainLoop
from fallmace.infra.run import RUN_FILE, RunDirectory, RunError, run_kind
from fallmace.infra.storage import DirectoryLock

TIMING = ("wall_s",)
"""Metrics fields that measure time: they differ between any two runs."""


def snapshot(directory: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def rows(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def leaves(path: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files if k != "__meta__"}


def numeric(path: pathlib.Path) -> dict[str, np.ndarray]:
    """An export's numeric arrays (its JSON meta, which holds file names and times, left out)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files if z[k].dtype.kind in "biuf"}


@pytest.fixture
def default_sigint():
    """Python's own Ctrl-C handler while the test runs, as in a fresh process (``DeferredInterrupt`` stands aside
    where another handler is installed)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def ctrl_c_after(monkeypatch, k: int) -> None:
    """A real SIGINT to this process as the host loop's step of iteration ``k`` returns, whatever the trainer."""
    real = TrainLoop.run_steps

    def run_steps(self, state, step, **kw):
        def stepped(state, i):
            out = step(state, i)
            if i + 1 == k:
                os.kill(os.getpid(), signal.SIGINT)
            return out

        return real(self, state, stepped, **kw)

    monkeypatch.setattr(TrainLoop, "run_steps", run_steps)


class Rules(abc.ABC):
    """The lifecycle's rules; a subclass names the trainer (its spec, its tiny config, how it runs)."""

    kind: str
    files: tuple[str, ...]
    """The run's exports, compared between the interrupted and the uninterrupted run."""
    refused: tuple[str, str]
    """A flag (and value) that a resume must refuse by name."""
    resumable: tuple[str, str, str] | None
    """A flag, value and dotted field that a resume takes (None: none)."""
    interrupt_after: int

    # --- per trainer ----------------------------------------------------------------------------------------------
    spec_at: str
    """Where the trainer's ``RunSpec`` is: "module:NAME"."""

    def spec(self):
        module, name = self.spec_at.split(":")
        return getattr(importlib.import_module(module), name)

    @abc.abstractmethod
    def config(self, directory: pathlib.Path, request):
        """The tiny config of a fresh run in ``directory``."""

    @abc.abstractmethod
    def parse(self, args: list[str]):
        """The command's config from its command line."""

    @abc.abstractmethod
    def main(self, config) -> None:
        """The command's own entry point (``fallmace <command>``)."""

    @abc.abstractmethod
    def resume(self, directory: pathlib.Path, config, request) -> None:
        """Continue the run in ``directory`` (as ``--resume`` does)."""

    def run_path(self, config) -> pathlib.Path:
        return pathlib.Path(config.run.out_dir) / config.run.run_name

    # --- the rules ------------------------------------------------------------------------------------------------
    def test_a_second_writer_is_refused_and_touches_nothing(self, tmp_path, request):
        config = self.config(tmp_path / "runs", request)
        directory = self.run_path(config)
        directory.mkdir(parents=True)
        (directory / "notes.txt").write_text("mine")
        held = DirectoryLock(directory)
        try:
            before = snapshot(directory)
            with pytest.raises(SystemExit, match=rf"{re.escape(str(directory))} is in use by process {os.getpid()} "):
                self.main(config)
            assert snapshot(directory) == before
        finally:
            held.release()

    def test_resume_refuses_a_changed_flag_by_name_and_takes_a_resumable_one(self, tmp_path, request):
        config = self.config(tmp_path / "runs", request)
        directory = self.run_path(config)
        RunDirectory(self.spec(), directory, config, resume=False).release()  # config.json and run.json, no training
        assert run_kind(directory) == self.kind and json.loads((directory / RUN_FILE).read_text())["kind"] == self.kind
        flag, value = self.refused
        with pytest.raises(SystemExit, match=rf"{flag} cannot change on a resume"):
            self.parse(self.resume_args(directory, [flag, value]))
        saved = self.spec().read_config(directory)
        if self.resumable:
            flag, value, field = self.resumable
            got = self.parse(self.resume_args(directory, [flag, value]))
            assert str(_get(got, field)) == value
            assert self.spec().identity(got) == self.spec().identity(saved)  # nothing else moved
        got = self.parse(self.resume_args(directory, []))
        assert self.spec().identity(got) == self.spec().identity(saved)

    def resume_args(self, directory: pathlib.Path, extra: list[str]) -> list[str]:
        return ["--resume", str(directory), *extra]

    @abc.abstractmethod
    def old_layout(self, data: dict) -> dict:
        """The config (JSON) as runs written before 2026-12-24 held it (before RunConfig, FallCostConfig and the
        fine-tuning's LearnerConfig were nested)."""

    def test_a_config_of_the_earlier_layout_reads_and_keeps_its_identity(self, tmp_path, request):
        spec = self.spec()
        config = self.config(tmp_path / "runs", request)
        old = self.old_layout(json.loads(json.dumps(dataclasses.asdict(config), default=str)))
        assert old != json.loads(json.dumps(dataclasses.asdict(config), default=str))
        (tmp_path / "old").mkdir()
        (tmp_path / "old" / spec.config_file).write_text(json.dumps(old))
        read = spec.read_config(tmp_path / "old")
        assert spec.identity(read) == spec.identity(config) == spec.identity_of(old)

    def test_a_resume_needs_a_checkpoint_and_a_new_run_refuses_one(self, tmp_path, request):
        config = self.config(tmp_path / "runs", request)
        directory = self.run_path(config)
        with pytest.raises(RunError, match="holds no checkpoint"):
            RunDirectory(self.spec(), directory, config, resume=True)
        with RunDirectory(self.spec(), directory, config, resume=False) as run:
            run.save({"w": np.zeros(2)}, 1)
        before = snapshot(directory)
        with pytest.raises(RunError, match=f"already holds a {self.kind} run"):
            RunDirectory(self.spec(), directory, config, resume=False)
        assert snapshot(directory) == before and not (directory / ".lock").exists()

    def test_an_interrupted_run_resumes_to_the_uninterrupted_result_each_row_once(self, reference, tmp_path, request,
                                                                                  monkeypatch, default_sigint):
        whole, _ = reference
        config = self.config(tmp_path / "runs", request)
        cut = self.run_path(config)
        with monkeypatch.context() as m:
            ctrl_c_after(m, self.interrupt_after)
            with pytest.raises((KeyboardInterrupt, SystemExit)):
                self.main(config)
        k = self.interrupt_after
        assert [r["iteration"] for r in rows(cut / self.spec().metrics)][-1] == k  # the iteration in flight was logged
        self.resume(cut, config, request)
        got, want = rows(cut / self.spec().metrics), rows(whole / self.spec().metrics)
        assert [r["iteration"] for r in got] == [r["iteration"] for r in want]
        assert len({r["iteration"] for r in got}) == len(got)  # each once
        for a, b in zip(got, want, strict=True):
            assert a.keys() == b.keys(), a["iteration"]
            for key in a.keys() - set(TIMING):
                np.testing.assert_allclose(np.asarray(a[key], float), np.asarray(b[key], float), rtol=1e-6,
                                           err_msg=f"iteration {a['iteration']}: {key}")
        a, b = leaves(cut / self.spec().checkpoint), leaves(whole / self.spec().checkpoint)
        assert a.keys() == b.keys()
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        for name in self.files:
            x, y = numeric(cut / name), numeric(whole / name)
            assert x.keys() == y.keys(), name
            for key in x:
                np.testing.assert_array_equal(x[key], y[key], err_msg=f"{name} {key}")
        assert not list(cut.glob("*.tmp")) and not (cut / ".lock").exists()

    def test_a_damaged_or_foreign_checkpoint_is_refused_with_nothing_overwritten(self, reference, tmp_path, request):
        whole, _ = reference
        spec = self.spec()
        config = spec.read_config(whole)
        # Another configuration: refused by the field's name.
        foreign = tmp_path / "foreign"
        shutil.copytree(whole, foreign)
        before = snapshot(foreign)
        changed = dataclasses.replace(config, seed=config.seed + 1)
        with pytest.raises(CheckpointError, match="another configuration .*differs in: seed"):
            RunDirectory(spec, foreign, changed, resume=True)
        assert snapshot(foreign) == before
        # Both checkpoints damaged (one cut short, one with a flipped byte): refused, every file as it was.
        damaged = tmp_path / "damaged"
        shutil.copytree(whole, damaged)
        ckpt, prev = damaged / spec.checkpoint, damaged / spec.previous_checkpoint
        data = bytearray(ckpt.read_bytes())
        if not prev.is_file():
            prev.write_bytes(bytes(data))
        ckpt.write_bytes(bytes(data[: len(data) // 2]))
        flipped = bytearray(prev.read_bytes())
        flipped[len(flipped) // 2] ^= 0xFF  # inside a leaf's bytes
        prev.write_bytes(bytes(flipped))
        before = snapshot(damaged)
        with pytest.raises(CorruptCheckpoint) as e:
            RunDirectory(spec, damaged, config, resume=True)
        assert "unreadable or corrupt" in str(e.value) or "CRC" in str(e.value), e.value
        with pytest.raises(SystemExit):
            self.resume(damaged, config, request)
        assert snapshot(damaged) == before


def _get(obj, dotted: str):
    for k in dotted.split("."):
        obj = getattr(obj, k)
    return obj


# ----------------------------------------------------------------------------- the trainers


class TestMACE(Rules):
    kind, files = "mace", ("policy.npz",)
    refused, resumable = ("--learner.learning-rate", "0.5"), ("--learner.iterations", "9", "learner.iterations")
    interrupt_after = 2  # between the checkpoints of 3 and the end

    spec_at = "fallmace.learning.training:MACE_RUN"

    def config(self, directory, request):
        import train

        cache = request.getfixturevalue("table_cache")
        return train.parse_cli([*scale_jobs.TINY, "--out-dir", str(directory), "--run-name", "r", "--cache-dir", str(cache)])

    def parse(self, args):
        import train

        return train.parse_cli(args)

    def main(self, config):
        import train

        train.main(config)

    def resume(self, directory, config, request):
        import train

        train.main(train.parse_cli(["--resume", str(directory), "--cache-dir", config.run.cache_dir, "--no-progress"]))

    def old_layout(self, data):
        return {k: v for k, v in data.items() if k != "run"} | data["run"]

    @pytest.fixture
    def reference(self, tiny_run):
        return tiny_run


def finetune_setting() -> dict:
    """test_finetune's tiny CPU setting (its compiled iteration is read back from the persistent cache), validated
    twice."""
    from fallmace.config import FINETUNE_LEARNER

    learner = dataclasses.replace(FINETUNE_LEARNER, iterations=4, rollouts=4, learning_rate=1e-3, temperature_start=0.2,
                                  temperature_floor=0.2, action_noise=0.2, eval_every=2, checkpoint_every=2)
    return {"learner": learner, "eval_falls": 4, "fixed_falls": True, "duration_s": 0.5}


class TestFinetune(Rules):
    kind, files = "finetune", ("policy.npz",)
    refused, resumable = ("--learner.learning-rate", "0.5"), ("--learner.iterations", "9", "learner.iterations")
    interrupt_after = 3  # between the checkpoints of 2 and 4

    spec_at = "fallmace.body.finetune:FINETUNE_RUN"

    def config(self, directory, request):
        from fallmace.config import FinetuneConfig, RandomFallsConfig

        # The source run matters only where the run trains (the tests that hold ``reference``, which needs tiny_run).
        source = request.getfixturevalue("tiny_run")[0] if "tiny_run" in request.fixturenames else directory / "source"
        return FinetuneConfig(run_dir=source, out=str(directory / "r"), progress=False,
                              random=RandomFallsConfig(push_min=3.0, push_max=6.0), **finetune_setting())

    def run_path(self, config):
        return pathlib.Path(config.out)

    def old_layout(self, data):
        from fallmace.config import FINETUNE_FLAT

        learner = data.pop("learner")
        return data | {old: learner[new] for old, new in FINETUNE_FLAT.items()}

    def resume_args(self, directory, extra):
        source = json.loads((directory / "finetune.json").read_text())["run_dir"]
        return [source, "--out", str(directory), "--resume", *extra]

    def parse(self, args):
        from fallmace.apps import finetune

        return finetune.parse_cli(args)

    def main(self, config):
        from fallmace.apps import finetune

        finetune.main(config)

    def resume(self, directory, config, request):
        self.main(dataclasses.replace(config, out=str(directory), resume=True))

    @slow_fixture(scope="class")
    @classmethod
    def reference(cls, tiny_run, tmp_path_factory):
        rules, out = cls(), tmp_path_factory.mktemp("finetune")
        config = rules.config(out, _Request(tiny_run=tiny_run))
        rules.main(config)
        return rules.run_path(config), out


TINY_PPO = dict(num_envs=16, batch_size=16, num_minibatches=4, unroll_length=5, num_eval_envs=16,
                num_timesteps=2 * 320, num_evals=2)
"""test_rl's tiny PPO (two updates, an evaluation after each)."""


class ResumedByPath(Rules):
    """A trainer whose command is a module's ``main``/``parse_cli`` and whose config's ``resume`` names the run."""

    module_at: str
    """The command's module (its ``main`` and ``parse_cli``)."""

    def module(self):
        return importlib.import_module(self.module_at)

    def parse(self, args):
        return self.module().parse_cli(args)

    def main(self, config):
        self.module().main(config)

    def resume(self, directory, config, request):
        self.main(dataclasses.replace(config, run=dataclasses.replace(config.run, resume=str(directory))))

    @slow_fixture(scope="class")
    @classmethod
    def reference(cls, tmp_path_factory):
        rules = cls()
        out = tmp_path_factory.mktemp(rules.kind)
        config = rules.config(out, None)
        rules.main(config)
        return rules.run_path(config), out

    def test_fallmace_eval_runs_it_beside_unplanned_without_a_mace_run(self, reference, tmp_path):
        """``fallmace eval RUN --full-body`` of a PPO or reflex run: its controller beside Unplanned on the same
        pushed falls, on the robot its config.json names; a controller that needs a MACE run is refused."""
        from fallmace.apps.main import main

        run, _ = reference
        main(["eval", str(run), "--full-body", "--pushes", "4", "--no-render", "--out", str(tmp_path / "eval")])
        body = json.loads((tmp_path / "eval" / "full_body" / "full_body.json").read_text())
        name = {"ppo": "joint", "reflex": "reflex"}[self.kind]
        assert body["controllers"] == ["unplanned", name] and body["n_falls"] == 3  # three stances at 4 N
        assert {r["controller"] for r in body["table1"]} == {"unplanned", name} and len(body["table1"]) == 6
        summary = json.loads((tmp_path / "eval" / "summary.json").read_text())
        assert summary["controllers"] == ["unplanned", name] and summary["robot"] == "bioloidgp"
        m = summary["full_body"]["mean_max_impulse"]
        assert m["unplanned"] > 0.3 and np.isfinite(m[name])
        with pytest.raises(SystemExit, match="needs a MACE run"):
            main(["eval", str(run), "--full-body", "--controllers", "unplanned,dp", "--out", str(tmp_path / "x")])
        with pytest.raises(SystemExit, match="add --full-body"):
            main(["eval", str(run), "--out", str(tmp_path / "y")])


class TestPPO(ResumedByPath):
    kind, files = "ppo", ("joint_policy.npz",)
    refused, resumable = ("--learning-rate", "0.5"), None
    interrupt_after = 1

    spec_at = "fallmace.rl.training:PPO_RUN"

    module_at = "fallmace.apps.train_ppo"

    def old_layout(self, data):
        env = data["env"]
        env = {k: v for k, v in env.items() if k != "cost"} | env["cost"]
        return {k: v for k, v in data.items() if k not in ("run", "env")} | {"env": env} | data["run"]

    def config(self, directory, request):
        from fallmace.rl.config import PPO_PRESETS

        return dataclasses.replace(PPO_PRESETS["quick"][1], run=RunConfig(out_dir=directory, run_name="r", progress=False),
                                   **TINY_PPO)


class TestReflex(ResumedByPath):
    kind, files = "reflex", ("reflex.npz",)
    refused, resumable = ("--population", "12"), ("--iterations", "9", "iterations")
    interrupt_after = 1

    spec_at = "fallmace.reflex.training:REFLEX_RUN"

    module_at = "fallmace.reflex.training"

    def old_layout(self, data):
        return {k: v for k, v in data.items() if k not in ("run", "cost")} | data["cost"] | data["run"]

    def config(self, directory, request):
        from fallmace.reflex.config import ReflexConfig

        return ReflexConfig(iterations=2, population=6, elites=2, falls=1, eval_falls=1, fixed_falls=True, seed=3,
                            duration_s=1.2, run=RunConfig(out_dir=directory, run_name="r", progress=False))


class _Request:
    """Stands in for pytest's ``request`` where a class fixture builds a config from fixtures it holds already."""

    def __init__(self, **fixtures):
        self.fixtures, self.fixturenames = fixtures, list(fixtures)

    def getfixturevalue(self, name):
        return self.fixtures[name]
