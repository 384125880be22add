"""Train the unified safe-falling policy (MACE, Kumar, Ha & Liu 2017) on the abstract model of a robot.

Derives the robot's abstract model, builds the DP planner, seeds the replay
buffer with DP experience, trains the MACE network, and writes a run directory:
config.json, dp_experience.npz, metrics.jsonl, training_curve.png,
checkpoint.npz, policy.npz (numpy deployment export) and summary.json (policy
against DP on 1000 held-out states). ``python train.py --preset quick`` is a
smoke run; ``--resume RUN_DIR`` continues a run from its last checkpoint;
``--seeds N`` trains N independent policies at once. Several hosts: set
FALLMACE_COORDINATOR, FALLMACE_NUM_PROCESSES and FALLMACE_PROCESS_ID (docs/scale.md).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib

from fallmace.config import DPConfig, LearnerConfig, ModelConfig, RepairConfig, StartConfig, TableConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    robot: str = "bioloidgp"
    """Robot: a folder name under robots/ or a path to a robot folder."""
    seed: int = 0
    """Seed of the run (initial states, DP experience, network, exploration)."""
    seeds: int = 1
    """Independent policies trained in one vmapped run (seeds seed, seed+1, ...; they share the DP experience).
    policy.npz is the first; policy_seed{S}.npz each; summary.json reports their spread."""
    n_tuples: int = 5000
    """DP transition tuples (s, a, s', r, c, done) seeding the replay buffer (the paper: 5000)."""
    n_test: int = 1000
    """Held-out states of N0 for the final policy-against-DP comparison."""
    out_dir: pathlib.Path = pathlib.Path("runs")
    """Parent directory of the run directories."""
    run_name: str = ""
    """Run directory name under out_dir (default: a timestamp)."""
    resume: str = ""
    """A run directory to continue from its last checkpoint (its config.json is used; other flags are ignored)."""
    cache_dir: str = ""
    """Cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)."""
    progress: bool = True
    """Show a progress bar."""
    learner: LearnerConfig = LearnerConfig()
    repair: RepairConfig = RepairConfig()
    dp: DPConfig = DPConfig()
    model: ModelConfig = ModelConfig()
    tables: TableConfig = TableConfig()
    start: StartConfig = StartConfig()

    def validate(self) -> "TrainConfig":
        for name, lo, hi in (("n_tuples", 1, 10_000_000), ("n_test", 1, 10_000_000), ("seeds", 1, 4096)):
            value = getattr(self, name)
            if not isinstance(value, int) or not lo <= value <= hi:
                raise ValueError(f"TrainConfig.{name} must be an integer in [{lo}, {hi}]; got {value!r}")
        self.learner.validate(), self.repair.validate(), self.dp.validate(), self.model.validate(), self.tables.validate(), self.start.validate()
        return self

    def identity(self) -> dict:
        """The fields a checkpoint must share to be resumed (not paths, progress or the resume flag)."""
        d = dataclasses.asdict(self)
        for k in ("out_dir", "run_name", "resume", "cache_dir", "progress"):
            d.pop(k)
        return json.loads(json.dumps(d, default=str))


PRESETS = {
    "paper": ("the papers' settings (default)", TrainConfig()),
    "quick": ("a smoke run: coarse DP, 500 tuples, 20 iterations, 100 test states",
              TrainConfig(n_tuples=500, n_test=100, tables=TableConfig(n_samples=2000),
                          dp=DPConfig(n_rdot=5, n_theta2=7, n_theta1=16, n_dtheta1=15, n_r1=5, batch=128),
                          learner=LearnerConfig(iterations=20, eval_every=10, eval_states=50, checkpoint_every=10))),
}


def main(config: TrainConfig) -> pathlib.Path:

    from fallmace.distributed import initialize_from_env

    try:
        initialize_from_env()
    except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None

    import jax

    from fallmace.abstract import make_model
    from fallmace.cli import from_dict, write_config
    from fallmace.describe import describe_robot
    from fallmace.feasibility import load_tables
    from fallmace.initial import make_start_distribution
    from fallmace.mace import parameter_count
    from fallmace.planner import load_planner
    from fallmace.robot import load_robot
    from fallmace.runtime import enable_compilation_cache
    from fallmace.training import Run, compare, is_writer, train

    writer = is_writer()
    log = print if writer else (lambda *a, **k: None)

    if config.resume:
        run_dir = pathlib.Path(config.resume)
        if not (run_dir / "config.json").is_file():
            raise SystemExit(f"--resume {run_dir}: not a run directory (no config.json)")
        config = dataclasses.replace(from_dict(TrainConfig, json.loads((run_dir / "config.json").read_text())),
                                     resume=str(run_dir), progress=config.progress, cache_dir=config.cache_dir)
    config.validate()
    enable_compilation_cache()
    if not config.resume:
        run_dir = config.out_dir / (config.run_name or datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
        if (run_dir / "checkpoint.npz").exists():
            raise SystemExit(f"{run_dir} already holds a run; pass --resume {run_dir} or another --run-name")
        if writer:
            write_config(config, run_dir / "config.json")

    spec = load_robot(config.robot)
    kin = load_tables(spec, config.tables, config.cache_dir or None)
    model = make_model(spec, kin, config.model)
    log(describe_robot(spec, kin), flush=True)
    planner = load_planner(model, spec.successors, kin, config.model, config.dp, config.cache_dir or None,
                           progress=lambda c, i, n: log(f"DP table {i}/{n} ({spec.part_names[c]})", flush=True), name=spec.name)
    run = Run(spec=spec, model=model, start=make_start_distribution(spec, config.start), planner=planner)
    result = train(run, config.learner, config.seed, config.n_tuples, run_dir, config.identity(),
                   resume=bool(config.resume), progress=config.progress, log=log, repair=config.repair, seeds=config.seeds)
    summary = compare(run, result, config.n_test)
    summary |= {"train_s": result["train_s"], "first_iteration_s": result["first_iteration_s"],
                "parameters": parameter_count(result["params"]) // config.seeds, "seeds_trained": config.seeds, "iterations": config.learner.iterations,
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
        log(f"{len(sd['seeds'])} seeds: mean reward {sd['mean']:.4f} +- {sd['std']:.4f} (min {sd['min']:.4f}, max {sd['max']:.4f})")
    log(f"run directory: {run_dir}")
    return run_dir


def parse_cli(args=None) -> TrainConfig:
    from fallmace.cli import parse

    return parse(TrainConfig, PRESETS, "paper", args, description=__doc__.split("\n\n")[0])


if __name__ == "__main__":
    main(parse_cli())
