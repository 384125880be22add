"""One run lifecycle for every trainer (MACE, fine-tuning, PPO, the reflex search): the run directory and its lock,
``config.json`` and the run's identity, resume, checkpoints, ``metrics.jsonl``, ``summary.json``, Ctrl-C and the
progress bar, and the one host loop that drives a trainer's jitted step (``docs/training.md``, "Run directories").

A trainer declares its ``RunSpec`` (its config class, which fields are no part of its identity, which a resume may
change, which were added later) and hands the host loop (``infra.loop.TrainLoop``) a step ``(state, i) -> (state,
row)``. The rules then
hold for every trainer alike, and ``tests/test_lifecycle.py`` checks each of them against each trainer:

- one writer per run directory (``storage.DirectoryLock``); a second is refused naming the holder;
- a new run refuses a directory that holds one; ``--resume`` refuses a directory without a checkpoint;
- ``--resume`` continues as the run's ``config.json`` says and refuses any other flag by name, except the ones the
  spec declares resumable (the iteration count) and the run's own (``--progress``, ``--cache-dir``);
- checkpoints are atomic, CRC-checked (``infra.checkpoint``) and rotated (the previous one is the fallback); one
  of another identity, or a damaged one, is refused with nothing overwritten;
- ``metrics.jsonl`` gets one row per iteration, appended after the step; a resume drops the rows past its
  checkpoint, so each iteration is logged once;
- a first Ctrl-C ends the iteration in flight, checkpoints it and stops; a second interrupts at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import typing
from collections.abc import Callable

from fallmace.infra.checkpoint import (
    CheckpointError,
    CorruptCheckpoint,
    check_identity,
    read_checkpoint,
    restore,
    save_checkpoint,
)
from fallmace.infra.storage import atomic_write, atomic_write_text, claim_directory

CONFIG_FILE = "config.json"
RUN_FILE = "run.json"
"""What kind of run a directory holds (``{"kind": ...}``); runs written before it are told by their files."""
CHECKPOINT = "checkpoint.npz"
PREVIOUS_CHECKPOINT = "checkpoint.prev.npz"
"""The checkpoint before the last one: the resume falls back on it when the newest is missing or damaged."""
METRICS = "metrics.jsonl"
SUMMARY = "summary.json"
RUN_FLAGS = ("run.resume", "run.progress", "run.cache_dir")
"""The fields of a run (``config.RunConfig``, not of its training) that a resume may always set."""


class RunError(ValueError):
    """A run directory or a resume that is refused (the message says what to do)."""


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """How one trainer's runs are kept: its config, its identity, its file names."""

    kind: str
    """The run's kind ("mace", "finetune", "ppo", "reflex"), written to ``run.json``."""
    config_cls: type
    """The trainer's frozen config dataclass."""
    command: str
    """The command that runs it (for messages: "fallmace ppo")."""
    volatile: tuple[str, ...] = ()
    """Config fields (dotted) that are no part of the identity: paths, names, progress."""
    resumable: tuple[str, ...] = ()
    """Config fields (dotted) that a resume may change (the iteration count)."""
    added_later: tuple[tuple[str, object], ...] = ()
    """(dotted field, default) of fields added after runs were made: an identity leaves them out at their defaults
    and a config.json without them reads them at the default, so older runs resume."""
    run_flags: tuple[str, ...] = RUN_FLAGS
    """The run's own fields that a resume may always set, the first the resume itself (a trainer without a nested
    ``RunConfig`` names its own)."""
    location: tuple[str, ...] = ()
    """Config fields that locate the run (finetune's source run and output directory): a resume takes them from
    its command line, as it takes ``resume``."""
    migrate: Callable[[dict], dict] | None = None
    """A config (JSON) of an earlier layout in this one (fields since nested); applied to every config.json read and
    every stored identity, so older runs read and resume."""
    config_file: str = CONFIG_FILE
    checkpoint: str = CHECKPOINT
    previous_checkpoint: str = PREVIOUS_CHECKPOINT
    metrics: str = METRICS
    summary: str = SUMMARY

    # --- identity ------------------------------------------------------------------------------------------------
    def identity(self, config) -> dict:
        """What a checkpoint must share to be resumed: the config without its volatile and resumable fields and
        without the later fields at their defaults."""
        return self.identity_of(_as_json(dataclasses.asdict(config)))

    def identity_of(self, d: dict) -> dict:
        """``identity`` of a config as JSON (also a stored identity, of an earlier layout too: idempotent)."""
        out = drop_fields(self.migrate(d) if self.migrate else d, self.volatile + self.resumable)
        for name, default in self.added_later:
            if _get(out, name, _MISSING) == _as_json(default):
                out = drop_fields(out, (name,))
        return out

    # --- config.json and resume ----------------------------------------------------------------------------------
    def read_config(self, directory: pathlib.Path):
        """The run's config from its config file, later fields missing from it at their defaults; ``RunError`` if
        it is missing or not a config of this kind."""
        from fallmace.infra.cli import from_dict

        path = pathlib.Path(directory) / self.config_file
        if not path.is_file():
            raise RunError(f"{directory} is not a {self.kind} run directory (no {self.config_file})")
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RunError(f"{path}: unreadable or truncated ({type(e).__name__}: {e})") from None
        data = self.migrate(data) if self.migrate else data
        for name, default in self.added_later:
            if _get(data, name, _MISSING) is _MISSING:
                _set(data, name, _as_json(default))
        try:
            return from_dict(self.config_cls, data)
        except (TypeError, ValueError) as e:
            raise RunError(f"{path}: not a valid {self.kind} run config ({e})") from None

    @property
    def resume_flags(self) -> tuple[str, ...]:
        return self.run_flags + self.resumable

    def resume_of(self, config):
        """The config's resume field (a run directory, or True for a trainer that resumes where it writes)."""
        return _get_attr(config, self.run_flags[0])

    def resume_config(self, directory: pathlib.Path, cli, given: set[str]):
        """The config of a resume: the run's own, with the resumable fields and the run flags that ``given`` (the
        dotted fields set on the command line) names taken from ``cli``. Any other flag is refused by name."""
        from fallmace.infra.cli import flag_of

        refused = sorted(set(given) - set(self.resume_flags) - set(self.location))
        if refused:
            names = ", ".join(flag_of(self.config_cls, name) for name in refused)
            allowed = ", ".join(flag_of(self.config_cls, n) for n in self.resume_flags[1:]
                                if not n.endswith("progress")) + ", --[no-]progress"
            raise RunError(f"--resume {directory} continues the run as its {self.config_file} says; {names} cannot "
                           f"change on a resume (beside it: {allowed})")
        config = self.read_config(directory)
        for name in self.resume_flags + self.location:
            if (name in given or name in (self.run_flags[0], *self.location)) and _has_field(self.config_cls, name):
                config = replace_dotted(config, name, _get_attr(cli, name))
        return config


_MISSING = object()


def _as_json(value):
    """``value`` as JSON reads it back (paths as strings, tuples as lists)."""
    return json.loads(json.dumps(value, default=str))


def _get(d: dict, dotted: str, default=None):
    node = d
    for k in dotted.split("."):
        if not isinstance(node, dict) or k not in node:
            return default
        node = node[k]
    return node


def _set(d: dict, dotted: str, value) -> None:
    *path, last = dotted.split(".")
    for k in path:
        d = d.setdefault(k, {})
    d[last] = value


def _get_attr(obj, dotted: str):
    for k in dotted.split("."):
        obj = getattr(obj, k)
    return obj


def _has_field(cls, dotted: str) -> bool:
    head, _, rest = dotted.partition(".")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if head not in fields:
        return False
    if not rest:
        return True
    return _has_field(typing.get_type_hints(cls)[head], rest)


def replace_dotted(config, dotted: str, value):
    """``dataclasses.replace`` of a nested (dotted) field."""
    head, _, rest = dotted.partition(".")
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: replace_dotted(getattr(config, head), rest, value)})


def drop_fields(config: dict, dotted: tuple[str, ...]) -> dict:
    """A copy of the nested (JSON) dict ``config`` without the (dotted) keys ``dotted``."""
    out = _as_json(config)
    for name in dotted:
        *path, last = name.split(".")
        node = out
        for k in path:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return out


def write_if_changed(path: pathlib.Path, text: str) -> None:
    """``text`` into ``path`` atomically, unless it holds that text already."""
    if not path.is_file() or path.read_text() != text:
        atomic_write_text(path, text)


def write_run_kind(directory: pathlib.Path, kind: str) -> None:
    """``run.json``: the kind of run ``directory`` holds (``run_kind`` reads it)."""
    write_if_changed(pathlib.Path(directory) / RUN_FILE, json.dumps({"kind": kind}) + "\n")


def run_kind(directory: pathlib.Path) -> str | None:
    """The kind of run in ``directory``: ``run.json``'s, or told by the files of a run written before it (a PPO
    run's joint_policy.npz, a reflex's reflex.npz, a fine-tuning's finetune.json, a MACE run's policy.npz and
    config.json); None if it holds none of these."""
    directory = pathlib.Path(directory)
    try:
        return json.loads((directory / RUN_FILE).read_text())["kind"]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    for name, kind in (("finetune.json", "finetune"), ("joint_policy.npz", "ppo"), ("reflex.npz", "reflex"),
                       ("policy.npz", "mace")):
        if (directory / name).is_file():
            return kind
    return None


# ----------------------------------------------------------------------------- the run directory


class RunDirectory:
    """A run directory claimed by this process: a new run (its config written) or a resume (its checkpoint there).
    ``writer`` False (processes other than the first of a ``jax.distributed`` run) claims and writes nothing but
    reads the same checkpoints. Release it with ``release`` or a ``with`` block."""

    def __init__(self, spec: RunSpec, path: pathlib.Path, config, resume: bool, writer: bool = True, log=print):
        self.spec, self.path, self.config, self.resumed = spec, pathlib.Path(path), config, resume
        self.writer, self.log = writer, log
        self.identity = spec.identity(config)
        self._lock = None
        if resume and not self.has_checkpoint():
            raise RunError(f"{self.path} holds no checkpoint ({spec.checkpoint}): the run stopped before its first "
                           f"one; start it again without --resume")
        if writer:
            self._lock = claim_directory(self.path, log)
        try:
            if not resume and self.has_checkpoint():
                raise RunError(f"{self.path} already holds a {spec.kind} run; pass --resume {self.path} or another "
                               f"run directory")
            # Read once, before anything is written: all checkpoints damaged, or the newest readable one of another
            # configuration, is refused here; ``load`` restores what was read.
            self._newest = self._read_newest() if resume else None
            if writer:
                from fallmace.infra.cli import config_text

                if not resume:  # rows of a run killed before its first checkpoint: this run starts afresh
                    self.metrics_path.unlink(missing_ok=True)
                write_if_changed(self.path / spec.config_file, config_text(config))  # a resume rewrites what changes
                write_run_kind(self.path, spec.kind)
        except BaseException:
            self.release()
            raise

    def _read_newest(self) -> tuple[pathlib.Path, dict, list, list[str]]:
        """(path, head, leaves, the problems of the newer ones) of the newest readable checkpoint, every leaf's CRC
        checked: the current one, or the previous where the current is missing or damaged. All damaged is refused
        (``CorruptCheckpoint``); so is the newest readable one of another configuration (``CheckpointError``, naming
        the fields), not passed over."""
        problems = []
        for path in (self.path / self.spec.checkpoint, self.path / self.spec.previous_checkpoint):
            if not path.is_file():
                problems.append(f"{path} is missing")
                continue
            try:
                head, arrays = read_checkpoint(path)
            except CorruptCheckpoint as e:
                problems.append(str(e))
                continue
            check_identity(path, head, self.identity, self.spec.identity_of)
            return path, head, arrays, problems
        raise CorruptCheckpoint("; ".join(problems))

    def has_checkpoint(self) -> bool:
        return any((self.path / n).is_file() for n in (self.spec.checkpoint, self.spec.previous_checkpoint))

    # --- checkpoints ---------------------------------------------------------------------------------------------
    def save(self, state, counter: int, extra: dict | None = None) -> None:
        """Write the checkpoint of ``state`` at ``counter``, keeping the one it replaces as the previous (a kill
        between the two renames leaves the previous one alone, which ``load`` then uses). Nothing where not the
        writer."""
        if not self.writer:
            return
        ckpt = self.path / self.spec.checkpoint
        if ckpt.is_file():
            os.replace(ckpt, self.path / self.spec.previous_checkpoint)
        save_checkpoint(ckpt, state, self.identity, counter, extra)

    def load(self, template) -> tuple[object, int | None, dict]:
        """(state, counter, extra) of the newest readable checkpoint (read when the directory was opened): the
        current one, or, when it is missing or damaged, the previous (said, and made the current one)."""
        path, head, arrays, problems = self._newest
        state = restore(path, head, arrays, template)
        if problems:
            self.log(f"{problems[0]}; resuming from the previous checkpoint {path}")
            if self.writer:
                os.replace(path, self.path / self.spec.checkpoint)
        self._newest = None  # the leaves are the state's now
        return state

    # --- metrics and summary -------------------------------------------------------------------------------------
    @property
    def metrics_path(self) -> pathlib.Path:
        return self.path / self.spec.metrics

    def append_metrics(self, row: dict) -> None:
        if self.writer:
            with self.metrics_path.open("a") as f:
                f.write(json.dumps(row) + "\n")

    def truncate_metrics(self, counter: int) -> list[int]:
        """Keep the rows up to ``counter`` (``truncate_metrics``); the iterations kept."""
        return truncate_metrics(self.metrics_path, counter) if self.writer else []

    def rows(self) -> list[dict]:
        """The rows of ``metrics.jsonl`` (a torn last line left out)."""
        return read_rows(self.metrics_path)

    def write_summary(self, summary: dict) -> None:
        if self.writer:
            atomic_write_text(self.path / self.spec.summary, json.dumps(summary, indent=2, default=str) + "\n")

    # --- the lock ------------------------------------------------------------------------------------------------
    def release(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def read_rows(path: pathlib.Path) -> list[dict]:
    """The JSON rows of a metrics file (none if it is absent; a torn line left out)."""
    out = []
    if pathlib.Path(path).is_file():
        for line in pathlib.Path(path).read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict):
                out.append(row)
    return out


def truncate_metrics(path: pathlib.Path, iteration: int) -> list[int]:
    """Keep the rows of a metrics file up to ``iteration`` (the checkpoint's; 0 for a fresh start, which keeps only
    an iteration-0 row: a trainer's starting evaluation), each iteration's first: after a crash a resume repeats the
    later iterations, and their rows must not appear twice. A torn line is dropped too. Returns the iterations kept."""
    if not pathlib.Path(path).is_file():
        return []
    kept, lines = [], []
    for line in pathlib.Path(path).read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        it = row.get("iteration") if isinstance(row, dict) else None
        if isinstance(it, int) and 0 <= it <= iteration and it not in kept:
            kept.append(it)
            lines.append(line)
    atomic_write(path, lambda f: f.write("".join(k + "\n" for k in lines).encode()))
    return kept


# ----------------------------------------------------------------------------- the commands


def parse_run_config(spec: RunSpec, args, prog: str, description: str, presets: dict | None = None,
                     default: str = "", resume_dir: Callable | None = None):
    """A trainer's config from its command line (``--preset`` picks the defaults where ``presets`` are given). With
    ``--resume``, the run's own config with the flags a resume may change (``RunSpec.resume_config``), from the
    directory ``resume_dir(config)`` (default: the spec's resume field). A bad value or a refused flag exits with one line."""
    import sys

    from fallmace.infra.cli import given_fields, parse, parse_plain

    args = sys.argv[1:] if args is None else list(args)
    if presets:
        config = parse(spec.config_cls, presets, default, args, description=description, prog=prog)
    else:
        config = parse_plain(spec.config_cls, args, description, prog)
    if not spec.resume_of(config):
        return config
    directory = pathlib.Path(resume_dir(config) if resume_dir else spec.resume_of(config))
    try:
        return spec.resume_config(directory, config, given_fields(spec.config_cls, args))
    except RunError as e:
        raise SystemExit(f"{prog}: {e}") from None


def new_run_path(out_dir, run_name: str, prefix: str = "") -> pathlib.Path:
    """``out_dir/run_name``, or ``out_dir/<prefix><timestamp>`` where no name is given."""
    import datetime

    return pathlib.Path(out_dir) / (run_name or datetime.datetime.now().strftime(f"{prefix}%Y%m%d-%H%M%S"))


def run_command(spec: RunSpec, config, path: pathlib.Path, work: Callable, prog: str, log=print):
    """``work(run)`` in the run directory ``path`` (a resume where the config's resume field says so), ``run.config``
    the config as it runs (``config.resolve_physics``: the simulator's backend named): a refused directory, config or
    checkpoint exits with one line; a Ctrl-C, after the checkpoint the loop wrote, exits with 130."""
    from fallmace.config import resolve_physics
    from fallmace.infra.storage import DirectoryInUse

    config = resolve_physics(config)
    try:
        with RunDirectory(spec, path, config, resume=bool(spec.resume_of(config)), log=log) as run:
            return work(run)
    except (ValueError, DirectoryInUse) as e:
        raise SystemExit(f"{prog}: {e}") from None
    except KeyboardInterrupt:
        raise SystemExit(130) from None


__all__ = ["CHECKPOINT", "CONFIG_FILE", "METRICS", "PREVIOUS_CHECKPOINT", "RUN_FILE", "SUMMARY", "CheckpointError",
           "CorruptCheckpoint", "RunDirectory", "RunError", "RunSpec", "read_rows", "replace_dotted", "run_kind",
           "truncate_metrics"]
