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

from fallmace.config import PRESETS, TrainConfig


def main(config: TrainConfig) -> pathlib.Path:
    """Run (or resume) a training run as ``config`` says; returns its run directory."""
    from fallmace.infra.distributed import initialize_from_env

    try:
        initialize_from_env()
    except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None

    import jax

    from fallmace.evaluation.compare import training_summary
    from fallmace.experiment import CONFIG_FILE, read_config
    from fallmace.infra.cli import write_config
    from fallmace.infra.runtime import enable_compilation_cache
    from fallmace.learning.mace import parameter_count
    from fallmace.learning.training import CHECKPOINT, is_writer, train
    from fallmace.model.describe import describe_robot

    writer = is_writer()
    log = print if writer else (lambda *a, **k: None)

    if config.resume:
        run_dir = pathlib.Path(config.resume)
        try:
            config = dataclasses.replace(read_config(run_dir), resume=str(run_dir), progress=config.progress,
                                         cache_dir=config.cache_dir)
        except ValueError as e:
            raise SystemExit(f"--resume {run_dir}: {e}") from None
    enable_compilation_cache()
    if not config.resume:
        run_dir = config.out_dir / (config.run_name or datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
        if (run_dir / CHECKPOINT).exists():
            raise SystemExit(f"{run_dir} already holds a run; pass --resume {run_dir} or another --run-name")
        if writer:
            write_config(config, run_dir / CONFIG_FILE)

    exp = _build(config, log)
    log(describe_robot(exp.spec, exp.tables), flush=True)
    result = train(exp, run_dir, resume=bool(config.resume), progress=config.progress, log=log)
    summary = training_summary(exp, result, config.n_test)
    summary |= {"train_s": result.train_s, "first_iteration_s": result.first_iteration_s,
                "parameters": parameter_count(result.seed_params(0)), "seeds_trained": config.seeds,
                "iterations": config.learner.iterations,
                "device": jax.devices()[0].device_kind, "devices": jax.device_count(), "processes": jax.process_count()}
    if writer:
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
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


def _build(config: TrainConfig, log):
    """The experiment of ``config``, printing each DP value table as it is built."""
    from fallmace.experiment import build_experiment

    return build_experiment(config, table_progress=lambda part, i, n: log(f"DP table {i}/{n} ({part})", flush=True))


def parse_cli(args=None) -> TrainConfig:
    """``TrainConfig`` from the command line (``--preset`` picks the defaults); a bad value exits with one line."""
    from fallmace.infra.cli import parse

    return parse(TrainConfig, PRESETS, "paper", args, description=__doc__.split("\n\n")[0], prog="train.py")


def cli() -> None:
    """The ``fallmace-train`` console script (same as ``python train.py``)."""
    main(parse_cli())


if __name__ == "__main__":
    cli()
