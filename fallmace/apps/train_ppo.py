"""Train a joint-space fall policy end to end in MJX with PPO (docs/rl.md); --resume RUN_DIR continues a run.

Each episode is a randomised pushed fall of the full robot (stance, push force,
duration, point and, with --env.random.push-angle-max, direction); the policy
sets joint position targets at --env.control-hz and is rewarded with minus the
fall's max 20 ms impulse. Writes a run directory (``infra.run``'s lifecycle):
config.json, metrics.jsonl, checkpoint.npz, joint_policy.npz (numpy deployment
export), training_curve.png and summary.json; ``fallmace eval RUN_DIR
--full-body`` puts it beside Unplanned. ``--preset quick`` is a CPU smoke run;
a first Ctrl-C (or ``timeout -s INT``) ends the update in flight, checkpoints
and stops.
"""

from __future__ import annotations

import pathlib

from fallmace.rl.config import PPO_PRESETS, PPOConfig

PROG = "fallmace ppo"


def main(config: PPOConfig) -> pathlib.Path:
    """Run (or, with ``config.run.resume``, continue) a PPO run; returns its run directory."""
    from fallmace.infra.run import new_run_path, run_command
    from fallmace.infra.runtime import prepare_mjx_process
    from fallmace.rl.training import PPO_RUN, run_ppo

    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    r = config.run
    run_dir = pathlib.Path(r.resume) if r.resume else new_run_path(r.out_dir, r.run_name, "ppo-")
    summary = run_command(PPO_RUN, config, run_dir, lambda run: run_ppo(run.config, run), PROG)
    print(f"{summary['env_steps']} environment steps in {summary['train_s']:.0f} s on {summary['device']}; "
          f"evaluation falls' mean max impulse {summary['eval_mean_max_impulse']}")
    print(f"run directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> PPOConfig:
    """``PPOConfig`` from the command line (``--preset`` picks the defaults); a bad value exits with one line. With
    ``--resume RUN``, the run's own config (a resume changes nothing else but the progress display)."""
    from fallmace.infra.run import parse_run_config
    from fallmace.rl.training import PPO_RUN

    return parse_run_config(PPO_RUN, args, PROG, __doc__.split("\n\n")[0], PPO_PRESETS, "gpu")


def cli(args=None) -> None:
    """``fallmace ppo``."""
    main(parse_cli(args))
