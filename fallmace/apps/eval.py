"""Evaluate a run of any kind: a MACE policy against the DP planner on the same states, any controller on the full robot.

    fallmace eval RUN_DIR                     # a MACE run: 1000 held-out states of N0
    fallmace eval RUN_DIR --states cases.npz  # given states
    fallmace eval RUN_DIR --sweep             # also stance x initial angular velocity
    fallmace eval RUN_DIR --full-body         # also the full robot in MJX (Table I, sweep, profiles)
    fallmace eval PPO_RUN --full-body         # a PPO (or reflex) run: its policy beside Unplanned in MJX
    fallmace eval RUN_DIR --full-body --controllers unplanned,dp,mace,ppo:PPO_RUN,reflex:robot

Writes RUN_DIR/eval/ (or --out): summary.json, report.md and, for a MACE run,
cases.csv, reward_histogram.png, impulse_vs_dtheta1.png, strategies.csv (and
sweep.csv, sweep.png); with --full-body, full_body/: table1.csv,
full_body_sweep.csv, full_body.md, impulse_profiles.png, traces_2017.npz and
filmstrips (where no GL is available, render them later with
``fallmace filmstrips RUN_DIR/eval/full_body``).

--states FILE.npz holds one row per case: 1-D arrays ``c1`` (int, index into
the robot's body parts, or ``c1_name`` strings instead), ``theta1`` (rad),
``dtheta1`` (rad/s), ``r1`` (m), and optionally ``dr1`` (m/s) and ``t`` (s),
which default to 0. A malformed field or a value outside the model's domain is
refused with one line naming it; states with dtheta1 <= 0 or r1 outside the
robot's range are scored with a warning that counts them.
"""

from __future__ import annotations

import json
import pathlib

from fallmace.config import EvalConfig

PROG = "fallmace eval"


def main(config: EvalConfig) -> pathlib.Path:
    """Evaluate a finished run as ``config`` says; returns the output directory. Bad input exits with one line."""
    from fallmace.infra.run import run_kind
    from fallmace.infra.runtime import enable_gpu_command_buffers, prepare_mjx_process

    out = pathlib.Path(config.out) if config.out else config.run_dir / "eval"
    try:
        kind = run_kind(config.run_dir)
        if kind not in ("ppo", "reflex") and not config.full_body:
            enable_gpu_command_buffers()  # the abstract model's loops (before the backends start)
        prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
        if kind in ("ppo", "reflex"):
            _evaluate_controller_run(config, kind, out)
        else:
            from fallmace.evaluation.report import run_evaluation
            from fallmace.experiment import load_run

            run_evaluation(load_run(config.run_dir, config.cache_dir or None), config, out)
    except ValueError as e:
        raise SystemExit(f"{PROG}: {e}") from None
    return out


def run_robot(run_dir: pathlib.Path, kind: str) -> str:
    """The robot of a PPO or reflex run: its config.json's (a merged reflex's: its first source run's)."""
    from fallmace.infra.run import CONFIG_FILE

    try:
        data = json.loads((run_dir / CONFIG_FILE).read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{run_dir}: no readable {CONFIG_FILE} of a {kind} run ({e})") from None
    if "robot" in data:
        return data["robot"]
    if data.get("runs"):  # fallmace merge-reflex: the runs it merged searched one robot
        return run_robot(pathlib.Path(data["runs"][0]), kind)
    raise ValueError(f"{run_dir}/{CONFIG_FILE} names no robot")


def _evaluate_controller_run(config: EvalConfig, kind: str, out: pathlib.Path) -> dict:
    """The full-body evaluation of a PPO or reflex run: its controller beside Unplanned (or ``--controllers``)."""
    from fallmace.evaluation.controllers import parse_controllers, subject_of_robot
    from fallmace.evaluation.report import guards_of, run_body_evaluation

    if not config.full_body:
        raise ValueError(f"{config.run_dir} is a {kind} run: it is evaluated on full-body falls; add --full-body")
    subject = subject_of_robot(run_robot(config.run_dir, kind), config.physics)
    names = config.controllers or f"unplanned,{kind}:{config.run_dir}"
    controllers = parse_controllers(names, subject, guards_of(config))
    return run_body_evaluation(subject, controllers, config, out, config.run_dir)


def parse_cli(args=None) -> EvalConfig:
    """``EvalConfig`` from the command line; a bad value exits with one line that names the field."""
    from fallmace.infra.cli import parse_plain

    return parse_plain(EvalConfig, args, __doc__, PROG)


def cli(args=None) -> None:
    """``fallmace eval`` (and ``python eval.py``)."""
    main(parse_cli(args))
