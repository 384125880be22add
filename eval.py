"""Evaluate a trained run's policy against the DP planner on the same initial states, in batch.

    python eval.py RUN_DIR                     # 1000 held-out states of N0
    python eval.py RUN_DIR --states cases.npz  # given states
    python eval.py RUN_DIR --sweep             # also stance x initial angular velocity
    python eval.py RUN_DIR --full-body         # also the full robot in MJX (Table I, sweep, profiles)

Writes RUN_DIR/eval/ (or --out): summary.json, cases.csv, reward_histogram.png,
impulse_vs_dtheta1.png, strategies.csv, report.md (and sweep.csv, sweep.png;
with --full-body, full_body/: table1.csv, full_body_sweep.csv, full_body.md,
impulse_profiles.png, traces_2017.npz and filmstrips; where no GL is available,
render them later with ``python -m fallmace.body.outputs RUN_DIR/eval/full_body``).

--states FILE.npz holds one row per case: 1-D arrays ``c1`` (int, index into
the robot's body parts, or ``c1_name`` strings instead), ``theta1`` (rad),
``dtheta1`` (rad/s), ``r1`` (m), and optionally ``dr1`` (m/s) and ``t`` (s),
which default to 0.
"""

from __future__ import annotations

import dataclasses
import pathlib

from tyro.conf import Positional


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    run_dir: Positional[pathlib.Path]
    """A run directory written by train.py (config.json and policy.npz)."""
    out: str = ""
    """Output directory (default: RUN_DIR/eval)."""
    states: str = ""
    """An .npz of initial states to evaluate instead of N0 (format in the description above)."""
    n_cases: int = 1000
    """Held-out states drawn from N0 when no --states file is given."""
    seed: int = 2018
    """Seed of the held-out states (train.py's final comparison uses 2018, its training curve 2017)."""
    sweep: bool = False
    """Also sweep stance x initial angular velocity (sweep.csv, sweep.png)."""
    sweep_dtheta1: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
    """Initial angular velocities of the sweep (rad/s), a push-magnitude proxy."""
    sweep_states: int = 100
    """Falls per sweep cell (the stance's N0 spread in theta1 and r1 at a fixed angular velocity)."""
    full_body: bool = False
    """Also evaluate in MJX on the full robot: stance x push under Unplanned, DP and the policy (full_body/)."""
    pushes: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
    """Pushes of the full-body sweep (N, on the back of the torso for 0.1 s)."""
    render: bool = True
    """Render filmstrips of the 2017 cases (needs MUJOCO_GL=egl or osmesa; skipped with a message otherwise)."""
    timing_repeats: int = 50
    """Repeats of the single-state query timings (the median is reported)."""
    time_tables: bool = True
    """Rebuild the DP tables once, uncached, to report dp_tables_s."""
    cache_dir: str = ""
    """Cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)."""

    def validate(self) -> "EvalConfig":
        for name, lo in (("n_cases", 1), ("sweep_states", 1), ("timing_repeats", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or not lo <= value <= 10_000_000:
                raise ValueError(f"EvalConfig.{name} must be an integer in [{lo}, 10000000]; got {value!r}")
        if not self.pushes or any(not 0 <= f <= 100 for f in self.pushes):
            raise ValueError(f"EvalConfig.pushes must be forces in [0, 100] N; got {self.pushes!r}")
        if not self.sweep_dtheta1 or any(not 0 < w < 50 for w in self.sweep_dtheta1):
            raise ValueError(f"EvalConfig.sweep_dtheta1 must be values in (0, 50) rad/s; got {self.sweep_dtheta1!r}")
        return self


def main(config: EvalConfig) -> pathlib.Path:
    from fallmace.eval_report import run_evaluation
    from fallmace.eval_run import load_run
    from fallmace.runtime import enable_compilation_cache

    try:
        config.validate()
        enable_compilation_cache()
        run = load_run(config.run_dir, config.cache_dir or None)
        out = pathlib.Path(config.out) if config.out else config.run_dir / "eval"
        run_evaluation(run, config, out)
    except ValueError as e:
        raise SystemExit(f"eval.py: {e}") from None
    return out


def parse_cli(args=None) -> EvalConfig:
    import tyro

    return tyro.cli(EvalConfig, args=args, description=__doc__)


if __name__ == "__main__":
    main(parse_cli())
