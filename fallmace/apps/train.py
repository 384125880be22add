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

import pathlib
import shutil

from fallmace.config import PRESETS, TrainConfig
from fallmace.infra.storage import DirectoryInUse


def main(config: TrainConfig) -> pathlib.Path:
    """Run (or resume) a training run as ``config`` says; returns its run directory. Bad input exits with one line per
    problem; so does a run directory that another live process holds."""
    from fallmace.infra.distributed import initialize_from_env
    from fallmace.infra.runtime import enable_gpu_command_buffers

    enable_gpu_command_buffers()  # before the backends start
    try:
        initialize_from_env()
    except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None
    from fallmace.experiment import InfeasibleConfig

    try:
        return _main(config)
    except InfeasibleConfig as e:
        raise SystemExit("\n".join(f"train.py: {p}" for p in e.problems)) from None
    except (ValueError, DirectoryInUse) as e:  # a RunError or a refused checkpoint among them
        raise SystemExit(f"train.py: {e}") from None


def _main(config: TrainConfig) -> pathlib.Path:
    import jax

    from fallmace.evaluation.compare import training_summary
    from fallmace.experiment import check_feasible
    from fallmace.infra.run import RunDirectory, new_run_path
    from fallmace.infra.runtime import enable_compilation_cache
    from fallmace.learning.mace import parameter_count
    from fallmace.learning.training import MACE_RUN, is_writer, saved_iteration, train
    from fallmace.model.describe import describe_robot

    writer = is_writer()
    log = print if writer else (lambda *a, **k: None)

    if config.run.resume:
        run_dir = pathlib.Path(config.run.resume)
        done = saved_iteration(run_dir)
        if done is not None and done > config.learner.iterations:
            raise ValueError(f"{run_dir}'s checkpoint is at iteration {done}, beyond LearnerConfig.iterations "
                             f"({config.learner.iterations}); pass at least that many")
    else:
        run_dir = new_run_path(config.run.out_dir, config.run.run_name)
    enable_compilation_cache()
    check_feasible(config)  # before any heavy work, and before a run directory exists
    created = not run_dir.exists()
    with RunDirectory(MACE_RUN, run_dir, config, resume=bool(config.run.resume), writer=writer, log=log) as run:
        try:
            exp = _build(config, log)
        except BaseException:
            if created and writer:  # nothing of a run was written yet: leave no directory behind
                run.release()
                shutil.rmtree(run_dir, ignore_errors=True)
            raise
        log(describe_robot(exp.spec, exp.tables), flush=True)
        result = train(exp, run, log=log)
        summary = training_summary(exp, result, config.n_test)
        summary |= {"train_s": result.train_s, "first_iteration_s": result.first_iteration_s,
                    "parameters": parameter_count(result.seed_params(0)), "seeds_trained": config.seeds,
                    "iterations": config.learner.iterations, "device": jax.devices()[0].device_kind,
                    "devices": jax.device_count(), "processes": jax.process_count()}
        run.write_summary(summary)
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
    """``TrainConfig`` from the command line (``--preset`` picks the defaults); a bad value exits with one line. With
    ``--resume RUN``, the run's own config with the flags a resume may change (``RunSpec.resume_config``)."""
    from fallmace.infra.run import parse_run_config
    from fallmace.learning.training import MACE_RUN

    return parse_run_config(MACE_RUN, args, "fallmace train", __doc__.split("\n\n")[0], PRESETS, "paper")


def cli(args=None) -> None:
    """``fallmace train`` (and ``python train.py``)."""
    main(parse_cli(args))
