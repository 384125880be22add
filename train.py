"""fallmace's main job: the robot's abstract model, derived and exercised.

The MACE trainer is not built yet. Today this job loads the robot, derives its
abstract model (mass, inertia, stances, kinematic feasibility tables), prints
it, and simulates falls from N0 under a myopic one-contact-ahead baseline,
writing everything into a run directory. ``python train.py --help`` lists the
settings; ``python train.py --preset quick`` is a smoke run.
"""

from __future__ import annotations

import dataclasses
import datetime
import pathlib

from fallmace.config import ModelConfig, StartConfig, TableConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    robot: str = "bioloidgp"
    """Robot: a folder name under robots/ or a path to a robot folder."""
    seed: int = 0
    """Seed of the initial states."""
    n_falls: int = 3
    """Falls from N0 to simulate and print."""
    out_dir: pathlib.Path = pathlib.Path("runs")
    """Parent directory of the run directories."""
    run_name: str = ""
    """Run directory name under out_dir (default: a timestamp)."""
    cache_dir: str = ""
    """Cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)."""
    model: ModelConfig = ModelConfig()
    tables: TableConfig = TableConfig()
    start: StartConfig = StartConfig()

    def validate(self) -> "TrainConfig":
        if self.n_falls < 1 or self.n_falls > 1000:
            raise ValueError(f"TrainConfig.n_falls must be in [1, 1000]; got {self.n_falls}")
        self.model.validate(), self.tables.validate(), self.start.validate()
        return self


PRESETS = {
    "paper": ("the papers' settings (default)", TrainConfig()),
    "quick": ("a smoke run: fewer table poses, one fall", TrainConfig(n_falls=1, tables=TableConfig(n_samples=2000))),
}


def main(config: TrainConfig) -> pathlib.Path:
    import jax
    import numpy as np

    from fallmace.abstract import make_model
    from fallmace.cli import write_config
    from fallmace.describe import describe_fall, describe_robot
    from fallmace.fall import simulate_fall
    from fallmace.feasibility import load_tables
    from fallmace.greedy import greedy_plan
    from fallmace.initial import check_state, make_start_distribution, sample_initial_states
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

    states, stances = sample_initial_states(make_start_distribution(spec, config.start), jax.random.key(config.seed), (config.n_falls,))
    check_state(states, len(spec.parts))
    plan = jax.jit(lambda s: greedy_plan(model, s))
    fall = jax.jit(lambda s, p, a: simulate_fall(model, s, p, a))
    text.append(f"{config.n_falls} falls from N0 (seed {config.seed}) under the myopic baseline "
                "(each contact: the grid action with the least impulse; not the DP planner):")
    for i in range(config.n_falls):
        state = jax.tree.map(lambda x: x[i], states)
        parts, actions = plan(state)
        result = fall(state, parts, actions)
        text.append(f"fall {i} ({spec.stances[int(stances[i])].name}):")
        text.append(describe_fall(spec, np.asarray(parts), result))
    report = "\n".join(text)
    print(report)
    (run_dir / "summary.txt").write_text(report + "\n")
    print(f"\nrun directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> TrainConfig:
    from fallmace.cli import parse

    return parse(TrainConfig, PRESETS, "paper", args, description=__doc__.split("\n\n")[0])


if __name__ == "__main__":
    main(parse_cli())
