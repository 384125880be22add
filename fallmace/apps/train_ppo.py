"""Train a joint-space fall policy end to end in MJX with Brax's PPO (docs/rl.md); --resume RUN_DIR continues a run.

Each episode is a randomised pushed fall of the full robot (stance, push force,
duration, point and, with --env.random.push-angle-max, direction); the policy
sets joint position targets at --env.control-hz and is rewarded with minus the
fall's max 20 ms impulse. Writes a run directory: config.json, metrics.jsonl,
checkpoint.msgpack, joint_policy.npz (numpy deployment export), training_curve.png
and summary.json; ``eval.py MACE_RUN --full-body --joint-policy RUN_DIR`` puts
it beside Unplanned, DP and MACE + IK. ``--preset quick`` is a CPU smoke run;
``--resume RUN_DIR`` continues a run from its checkpoint; a first Ctrl-C (or
``timeout -s INT``) ends the update in flight, evaluates, checkpoints and stops.
"""

from __future__ import annotations

import dataclasses
import datetime
import pathlib

from fallmace.rl.config import PPO_PRESETS, PPOConfig


def main(config: PPOConfig, resume: str = "") -> pathlib.Path:
    """Run (or resume) a PPO run; returns its run directory."""
    from fallmace.experiment import CONFIG_FILE
    from fallmace.infra.cli import from_dict, write_config
    from fallmace.infra.runtime import prepare_mjx_process
    from fallmace.infra.storage import DirectoryInUse, claim_directory
    from fallmace.rl.training import CHECKPOINT, run_ppo

    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    if resume:
        run_dir = pathlib.Path(resume)
        import json

        try:
            saved = from_dict(PPOConfig, json.loads((run_dir / CONFIG_FILE).read_text()))
        except (OSError, ValueError) as e:
            raise SystemExit(f"--resume {run_dir}: no readable {CONFIG_FILE} ({e})") from None
        if not (run_dir / CHECKPOINT).is_file():
            raise SystemExit(f"--resume {run_dir}: no {CHECKPOINT} to continue from")
        config = dataclasses.replace(saved, progress=config.progress)
    else:
        run_dir = pathlib.Path(config.out_dir) / (config.run_name or datetime.datetime.now().strftime("ppo-%Y%m%d-%H%M%S"))
    try:
        lock = claim_directory(run_dir)  # one writer per run directory (docs/training.md)
    except DirectoryInUse as e:
        raise SystemExit(f"train_ppo.py: {e}") from None
    try:
        if not resume:
            if (run_dir / CHECKPOINT).exists():
                raise SystemExit(f"{run_dir} already holds a run; pass --resume {run_dir} or another --run-name")
            write_config(config, run_dir / CONFIG_FILE)
        summary = run_ppo(config, run_dir, resume=bool(resume))
    except ValueError as e:
        raise SystemExit(f"train_ppo.py: {e}") from None
    except KeyboardInterrupt:  # after the checkpoint that run_ppo wrote and logged
        raise SystemExit(130) from None
    finally:
        lock.release()
    print(f"{summary['env_steps']} environment steps in {summary['train_s']:.0f} s on {summary['device']}; "
          f"evaluation falls' mean max impulse {summary['eval_mean_max_impulse']}")
    print(f"run directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> tuple[PPOConfig, str]:
    """(config, resume) from the command line (``--preset`` picks the defaults); a bad value exits with one line."""
    import argparse
    import sys

    from fallmace.infra.cli import parse

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--resume", default="")
    known, rest = pre.parse_known_args(sys.argv[1:] if args is None else list(args))
    config = parse(PPOConfig, PPO_PRESETS, "gpu", rest, description=__doc__.split("\n\n")[0], prog="train_ppo.py")
    return config, known.resume


def cli() -> None:
    """The ``fallmace-train-ppo`` console script (same as ``python train_ppo.py``)."""
    main(*parse_cli())


if __name__ == "__main__":
    cli()
