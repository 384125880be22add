"""Evaluate a trained run's policy against the DP planner on the same initial states, in batch.

    python eval.py RUN_DIR                     # 1000 held-out states of N0
    python eval.py RUN_DIR --states cases.npz  # given states
    python eval.py RUN_DIR --sweep             # also stance x initial angular velocity
    python eval.py RUN_DIR --full-body         # also the full robot in MJX (Table I, sweep, profiles)

Writes RUN_DIR/eval/ (or --out): summary.json, cases.csv, reward_histogram.png,
impulse_vs_dtheta1.png, strategies.csv, report.md (and sweep.csv, sweep.png;
with --full-body, full_body/: table1.csv, full_body_sweep.csv, full_body.md,
impulse_profiles.png, traces_2017.npz and filmstrips; where no GL is available,
render them later with ``python -m fallmace.evaluation.full_body_report RUN_DIR/eval/full_body``).

--states FILE.npz holds one row per case: 1-D arrays ``c1`` (int, index into
the robot's body parts, or ``c1_name`` strings instead), ``theta1`` (rad),
``dtheta1`` (rad/s), ``r1`` (m), and optionally ``dr1`` (m/s) and ``t`` (s),
which default to 0. A malformed field or a value outside the model's domain is
refused with one line naming it; states with dtheta1 <= 0 or r1 outside the
robot's range are scored with a warning that counts them.
"""

from __future__ import annotations

import pathlib

from fallmace.config import EvalConfig


def main(config: EvalConfig) -> pathlib.Path:
    """Evaluate a finished run as ``config`` says; returns the output directory. Bad input exits with one line."""
    from fallmace.evaluation.report import run_evaluation
    from fallmace.experiment import load_run
    from fallmace.infra.runtime import prepare_mjx_process

    try:
        prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
        run = load_run(config.run_dir, config.cache_dir or None)
        out = pathlib.Path(config.out) if config.out else config.run_dir / "eval"
        run_evaluation(run, config, out)
    except ValueError as e:
        raise SystemExit(f"eval.py: {e}") from None
    return out


def parse_cli(args=None) -> EvalConfig:
    """``EvalConfig`` from the command line; a bad value exits with one line that names the field."""
    from fallmace.infra.cli import parse_plain

    return parse_plain(EvalConfig, args, __doc__, "eval.py")


def cli() -> None:
    """The ``fallmace-eval`` console script (same as ``python eval.py``)."""
    main(parse_cli())


if __name__ == "__main__":
    cli()
