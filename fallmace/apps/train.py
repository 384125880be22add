"""Train the unified safe-falling policy (MACE, Kumar, Ha & Liu 2017) on the abstract model of a robot.

Derives the robot's abstract model, builds the DP planner, seeds the replay
buffer with DP experience, trains the MACE network, and writes a run directory:
config.json, dp_experience.npz, metrics.jsonl, training_curve.png,
checkpoint.npz, policy.npz (numpy deployment export) and summary.json (policy
against DP on 1000 held-out states). ``--preset quick`` is a smoke run;
``--resume RUN_DIR`` continues a run from its last checkpoint; ``--seeds N``
trains N independent policies at once. Several hosts: set
FALLMACE_COORDINATOR, FALLMACE_NUM_PROCESSES and FALLMACE_PROCESS_ID (docs/scale.md).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib
import shutil
import sys

from fallmace.config import PRESETS, RESUMABLE, TrainConfig, drop_fields
from fallmace.infra.storage import DirectoryInUse, atomic_write, claim_directory


def main(config: TrainConfig) -> pathlib.Path:
    """Run (or resume) a training run as ``config`` says; returns its run directory. Bad input exits with one line per
    problem; so does a run directory that another live process holds."""
    from fallmace.infra.distributed import initialize_from_env

    try:
        initialize_from_env()
    except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None
    from fallmace.experiment import InfeasibleConfig

    try:
        return _main(config)
    except InfeasibleConfig as e:
        raise SystemExit("\n".join(f"train.py: {p}" for p in e.problems)) from None
    except (ValueError, DirectoryInUse) as e:
        raise SystemExit(f"train.py: {e}") from None


def _main(config: TrainConfig) -> pathlib.Path:
    import jax

    from fallmace.evaluation.compare import training_summary
    from fallmace.experiment import CONFIG_FILE, check_feasible, read_config
    from fallmace.infra.cli import write_config
    from fallmace.infra.runtime import enable_compilation_cache
    from fallmace.learning.mace import parameter_count
    from fallmace.learning.training import CHECKPOINT, PREVIOUS_CHECKPOINT, is_writer, saved_iteration, train
    from fallmace.model.describe import describe_robot

    writer = is_writer()
    log = print if writer else (lambda *a, **k: None)

    if config.resume:
        run_dir = pathlib.Path(config.resume)
        check_resumable(config, read_config(run_dir))
        if not ((run_dir / CHECKPOINT).is_file() or (run_dir / PREVIOUS_CHECKPOINT).is_file()):
            raise ValueError(f"{run_dir} holds no checkpoint ({CHECKPOINT}): the run stopped before its first one; "
                             f"start it again without --resume, with its flags and --run-name {run_dir.name}")
        done = saved_iteration(run_dir)
        if done is not None and done > config.learner.iterations:
            raise ValueError(f"{run_dir}'s checkpoint is at iteration {done}, beyond LearnerConfig.iterations "
                             f"({config.learner.iterations}); pass at least that many")
    else:
        run_dir = config.out_dir / (config.run_name or datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    enable_compilation_cache()
    check_feasible(config)  # before any heavy work, and before a run directory exists
    created = not run_dir.exists()
    lock = claim_directory(run_dir, log) if writer else None
    try:
        if not config.resume:
            if (run_dir / CHECKPOINT).exists() or (run_dir / PREVIOUS_CHECKPOINT).exists():
                raise ValueError(f"{run_dir} already holds a run; pass --resume {run_dir} or another --run-name")
        if writer:
            write_config(config, run_dir / CONFIG_FILE)
        try:
            exp = _build(config, log)
        except BaseException:
            if created and writer:  # nothing of a run was written yet: leave no directory behind
                lock.release()
                shutil.rmtree(run_dir, ignore_errors=True)
            raise
        log(describe_robot(exp.spec, exp.tables), flush=True)
        result = train(exp, run_dir, resume=bool(config.resume), progress=config.progress, log=log)
        summary = training_summary(exp, result, config.n_test)
        summary |= {"train_s": result.train_s, "first_iteration_s": result.first_iteration_s,
                    "parameters": parameter_count(result.seed_params(0)), "seeds_trained": config.seeds,
                    "iterations": config.learner.iterations, "device": jax.devices()[0].device_kind,
                    "devices": jax.device_count(), "processes": jax.process_count()}
        if writer:
            atomic_write(run_dir / "summary.json", lambda f: f.write((json.dumps(summary, indent=2) + "\n").encode()))
    finally:
        if lock is not None:
            lock.release()
    log(f"\n{'':24}{'policy':>10}{'DP':>10}")
    log(f"{'mean reward':24}{summary['policy_mean_reward']:10.4f}{summary['dp_mean_reward']:10.4f}")
    log(f"{'mean max impulse (N s)':24}{summary['policy_mean_max_impulse']:10.4f}{summary['dp_mean_max_impulse']:10.4f}")
    log(f"policy wins {100 * summary['policy_win_rate']:.1f}% of {summary['n_cases']} held-out states; "
        f"training {summary['train_s']:.0f} s ({summary['parameters']} parameters)")
    if "seeds" in summary:
        sd = summary["seeds"]
        log(f"{len(sd['seeds'])} seeds: mean reward {sd['mean']:.4f} +- {sd['std']:.4f} "
            f"(min {sd['min']:.4f}, max {sd['max']:.4f})")
    log(f"run directory: {run_dir}")
    return run_dir


RESUME_FLAGS = ("resume", "progress", "cache_dir", *RESUMABLE)
"""The flags that may be given beside ``--resume``: all others would change the run, and are refused by name."""


def check_resumable(config: TrainConfig, run_config: TrainConfig) -> None:
    """Refuse a resume whose ``config`` differs from the run's ``config.json`` in a field a resume may not change."""
    mine, theirs = drop_fields(config.identity(), RESUMABLE), drop_fields(run_config.identity(), RESUMABLE)
    if mine != theirs:
        diff = _differences(mine, theirs)
        raise ValueError(f"--resume {config.resume}: the run's config.json differs in {', '.join(diff)}; a resume may "
                         f"change only --learner.iterations")


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(prefix + k)
    return out


def resume_config(cli: TrainConfig, given: set[str]) -> TrainConfig:
    """The config of ``--resume RUN`` with the flags ``given`` beside it: the run's ``config.json``, with
    ``--learner.iterations`` (to train on), ``--cache-dir`` and ``--[no-]progress`` applied; any other flag is refused
    by name (it would change the run). Exits with one line."""
    from fallmace.experiment import read_config

    run_dir = pathlib.Path(cli.resume)
    refused = sorted(given - set(RESUME_FLAGS))
    if refused:
        names = ", ".join("--" + name.replace("_", "-") for name in refused)
        raise SystemExit(f"train.py: --resume {run_dir} continues the run as its config.json says; {names} cannot "
                         f"change on a resume (beside it: --learner.iterations, --cache-dir, --[no-]progress)")
    try:
        config = read_config(run_dir)
    except ValueError as e:
        raise SystemExit(f"train.py: --resume {run_dir}: {e}") from None
    learner = config.learner
    if "learner.iterations" in given:
        learner = dataclasses.replace(learner, iterations=cli.learner.iterations)
    return dataclasses.replace(config, resume=str(run_dir), progress=cli.progress, cache_dir=cli.cache_dir,
                               learner=learner)


def _build(config: TrainConfig, log):
    """The experiment of ``config``, printing each DP value table as it is built."""
    from fallmace.experiment import build_experiment

    return build_experiment(config, table_progress=lambda part, i, n: log(f"DP table {i}/{n} ({part})", flush=True))


def parse_cli(args=None) -> TrainConfig:
    """``TrainConfig`` from the command line (``--preset`` picks the defaults); a bad value exits with one line. With
    ``--resume RUN``, the run's own config with the flags a resume may change (``resume_config``)."""
    from fallmace.infra.cli import given_fields, parse

    args = sys.argv[1:] if args is None else list(args)
    config = parse(TrainConfig, PRESETS, "paper", args, description=__doc__.split("\n\n")[0], prog="train.py")
    return resume_config(config, given_fields(TrainConfig, args)) if config.resume else config


def cli() -> None:
    """The ``fallmace-train`` console script (same as ``python train.py``)."""
    main(parse_cli())


if __name__ == "__main__":
    cli()
