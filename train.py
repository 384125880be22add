"""fallmace's main job: derive the robot's abstract model and the DP experience that training starts from.

The MACE trainer is not built yet. Today this job loads the robot, derives its
abstract model (mass, inertia, stances, kinematic feasibility tables), builds
the DP planner's value tables, plans falls from N0 and writes their transition
tuples (the seed experience of training) into a run directory, with the DP's
mean max impulse and reward. ``python train.py --help`` lists the settings;
``python train.py --preset quick`` is a smoke run.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib

from fallmace.config import DPConfig, ModelConfig, StartConfig, TableConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    robot: str = "bioloidgp"
    """Robot: a folder name under robots/ or a path to a robot folder."""
    seed: int = 0
    """Seed of the initial states."""
    n_falls: int = 3
    """Planned falls from N0 to print in full."""
    n_tuples: int = 5000
    """DP transition tuples (s, a, s', r, c, done) to generate from N0 (the paper: 5000)."""
    out_dir: pathlib.Path = pathlib.Path("runs")
    """Parent directory of the run directories."""
    run_name: str = ""
    """Run directory name under out_dir (default: a timestamp)."""
    cache_dir: str = ""
    """Cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)."""
    dp: DPConfig = DPConfig()
    model: ModelConfig = ModelConfig()
    tables: TableConfig = TableConfig()
    start: StartConfig = StartConfig()

    def validate(self) -> "TrainConfig":
        if self.n_falls < 1 or self.n_falls > 1000:
            raise ValueError(f"TrainConfig.n_falls must be in [1, 1000]; got {self.n_falls}")
        if self.n_tuples < 1 or self.n_tuples > 10_000_000:
            raise ValueError(f"TrainConfig.n_tuples must be in [1, 10000000]; got {self.n_tuples}")
        self.model.validate(), self.tables.validate(), self.start.validate(), self.dp.validate()
        return self


PRESETS = {
    "paper": ("the papers' settings (default)", TrainConfig()),
    "quick": ("a smoke run: fewer table poses, a coarse DP, 200 tuples",
              TrainConfig(n_falls=1, n_tuples=200, tables=TableConfig(n_samples=2000),
                          dp=DPConfig(n_rdot=5, n_theta2=7, n_theta1=16, n_dtheta1=15, n_r1=5, batch=128))),
}


def main(config: TrainConfig) -> pathlib.Path:
    import time

    import jax
    import numpy as np

    from fallmace.abstract import make_model
    from fallmace.cli import write_config
    from fallmace.describe import describe_fall, describe_robot
    from fallmace.feasibility import load_tables
    from fallmace.initial import check_state, make_start_distribution, sample_initial_states
    from fallmace.planner import experience, load_planner, save_experience
    from fallmace.robot import load_robot
    from fallmace.runtime import enable_compilation_cache

    config.validate()
    enable_compilation_cache()
    run_dir = config.out_dir / (config.run_name or datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    write_config(config, run_dir / "config.json")

    spec = load_robot(config.robot)
    tables = load_tables(spec, config.tables, config.cache_dir or None)
    model = make_model(spec, tables, config.model)
    text = [describe_robot(spec, tables), ""]
    print(text[0], flush=True)

    t0 = time.perf_counter()
    planner = load_planner(model, spec.successors, tables, config.model, config.dp, config.cache_dir or None,
                           progress=lambda c, i, n: print(f"  DP table {i}/{n} ({spec.part_names[c]})", flush=True), name=spec.name)
    t_tables = time.perf_counter() - t0
    text.append(f"DP value tables: {'cache' if planner.from_cache else f'built in {t_tables:.1f} s'} "
                f"({config.dp.n_theta1}x{config.dp.n_dtheta1}x{config.dp.n_r1} grid, {config.dp.table_method} method; "
                f"actions {config.dp.n_rdot} rdot x {config.dp.n_theta2} theta2 x every {config.model.dt * 1e3:g} ms)")

    key = jax.random.key(config.seed)
    states, stances = sample_initial_states(make_start_distribution(spec, config.start), key, (max(config.n_tuples, config.n_falls),))
    check_state(states, len(spec.parts))
    t0 = time.perf_counter()
    tuples = experience(planner, states, config.n_tuples)
    t_plans = time.perf_counter() - t0
    n_falls_used = int(tuples["fall"].max()) + 1
    save_experience(run_dir / "dp_experience.npz", tuples, {"config": json.loads((run_dir / "config.json").read_text()),
                                                             "n_falls": n_falls_used})
    shown = jax.tree.map(lambda x: np.asarray(x)[:n_falls_used], states)
    plan = planner.plan(shown)
    result = planner.replay(shown, plan)
    text.append(f"DP experience: {len(tuples['reward'])} tuples from {n_falls_used} falls of N0 (seed {config.seed}) "
                f"in {t_plans:.1f} s -> {run_dir / 'dp_experience.npz'}")
    text.append(f"DP over those falls: mean max impulse {float(np.mean(result.max_impulse)):.4f} N s, "
                f"mean min reward {float(np.mean(result.min_reward)):.4f}")
    for i in range(config.n_falls):
        one = result.fall(i)
        text.append(f"fall {i} ({spec.stances[int(stances[i])].name}), DP plan:")
        text.append(describe_fall(spec, np.asarray(plan.parts)[i], one))
    report = "\n".join(text[1:])
    print(report)
    (run_dir / "summary.txt").write_text("\n".join(text) + "\n")
    print(f"\nrun directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> TrainConfig:
    from fallmace.cli import parse

    return parse(TrainConfig, PRESETS, "paper", args, description=__doc__.split("\n\n")[0])


if __name__ == "__main__":
    main(parse_cli())
