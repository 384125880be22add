"""One experiment from one config: the only place that wires robot -> kinematic tables -> abstract model -> planner
-> network (-> the MJX scene), and the one reader of a run directory.

    exp = build_experiment(TrainConfig())          # what a run needs, from its config alone
    run = load_run("runs/<run>")                   # a finished run: its experiment and trained parameters

``train.py``, ``eval.py``, the benchmarks and the test workers all build through here.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from collections.abc import Callable

import jax

from fallmace.config import TrainConfig
from fallmace.learning import mace
from fallmace.learning.checkpoint import load_exported_params
from fallmace.model.abstract import FallModel, make_model
from fallmace.model.feasibility import KinematicTables, load_tables
from fallmace.model.initial import StartDistribution, make_start_distribution
from fallmace.model.robot import RobotSpec, load_robot
from fallmace.planning import dp
from fallmace.planning.dp import longest_path
from fallmace.planning.planner import Planner, load_planner

CONFIG_FILE = "config.json"
POLICY_FILE = "policy.npz"


@dataclasses.dataclass(frozen=True)
class FullBody:
    """The full robot in MJX: the scene and the kinematics the IK works on."""

    scene: object
    """``body.scene.Scene``."""
    kin: object
    """``body.ik.Kinematics``."""


@dataclasses.dataclass(frozen=True, eq=False)
class Experiment:
    """Everything a run needs besides its trained parameters, built from its config (``build_experiment``)."""

    config: TrainConfig
    spec: RobotSpec
    tables: KinematicTables
    """The kinematic feasibility tables."""
    model: FallModel
    start: StartDistribution
    """N0, the initial-state distribution."""
    planner: Planner
    net: mace.MACE

    @property
    def depth(self) -> int:
        """Contacts of a policy fall: the contact graph's longest path, plus the no-stopper end."""
        return longest_path(self.spec.successors) + 1

    @functools.cached_property
    def body(self) -> FullBody:
        """The MJX scene of the robot and its IK kinematics (built on first use)."""
        from fallmace.body import ik
        from fallmace.body.scene import make_scene

        scene = make_scene(self.spec)
        return FullBody(scene=scene, kin=ik.make_kinematics(scene))


class InfeasibleConfig(ValueError):
    """A config that cannot run on this machine or contradicts itself; ``problems`` holds one line per reason."""

    def __init__(self, problems: list[str]):
        self.problems = problems
        super().__init__("; ".join(problems))


def feasibility_problems(config: TrainConfig, spec: RobotSpec, host_bytes: int, device_bytes: int) -> list[str]:
    """What stops ``config`` from running for robot ``spec`` on a machine of ``host_bytes`` of memory and
    ``device_bytes`` per device, found before any heavy work: a minibatch or DP seed larger than the buffer, and
    the estimated memory of the kinematic tables, the DP grids and search, and a training iteration."""
    from fallmace.learning import learner
    from fallmace.model.feasibility import table_bytes

    problems, lc = [], config.learner
    if lc.minibatch > lc.buffer_size:
        problems.append(f"LearnerConfig.minibatch ({lc.minibatch}) must be at most LearnerConfig.buffer_size "
                        f"({lc.buffer_size})")
    if config.n_tuples > lc.buffer_size:
        problems.append(f"LearnerConfig.buffer_size ({lc.buffer_size}) must hold the TrainConfig.n_tuples "
                        f"({config.n_tuples}) DP tuples that seed it")
    af = config.action_filter
    dp_host, dp_device = dp.memory_bytes(len(spec.part_names), int(spec.successors.sum(1).max()), config.dp)
    train_device = learner.memory_bytes(lc, spec.n_experts, longest_path(spec.successors) + 1,
                                        af.n_theta2 * af.n_delta if af.window > 0 else 1, config.seeds)
    needs = (("the kinematic tables", table_bytes(len(spec.edges), config.tables), host_bytes, "host",
              "TableConfig.r_bins, theta2_bins or n_samples"),
             ("the DP value tables", dp_host, host_bytes, "host", "DPConfig.n_theta1, n_dtheta1, n_r1 or n_rdot"),
             ("the DP search", dp_device, device_bytes, "device",
              "DPConfig.batch, n_rdot, n_theta2 or the value-table grid"),
             ("a training iteration", train_device, device_bytes, "device",
              "LearnerConfig.buffer_size, minibatch, rollouts or eval_states, or TrainConfig.seeds"))
    for what, need, have, where, lower in needs:
        if need > have:
            problems.append(f"{what}: about {_gib(need)} of {where} memory needed, more than the {_gib(have)} here; "
                            f"lower {lower}")
    return problems


def check_feasible(config: TrainConfig, spec: RobotSpec | None = None) -> RobotSpec:
    """Refuse (``InfeasibleConfig``) a config that ``feasibility_problems`` finds cannot run here; cheap (loads the
    robot's MJCF, builds nothing). Returns the robot spec."""
    from fallmace.infra.runtime import machine_memory

    spec = load_robot(config.robot) if spec is None else spec
    problems = feasibility_problems(config, spec, *machine_memory())
    if problems:
        raise InfeasibleConfig(problems)
    return spec


def _gib(n: int) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**27 else f"{n / 2**20:.0f} MiB"


def build_experiment(config: TrainConfig, table_progress: Callable[[str, int, int], None] | None = None, mesh=None) -> Experiment:
    """The robot spec, its kinematic tables, the abstract model, N0, the DP planner and the MACE network of ``config``.

    Refused first (``InfeasibleConfig``) if it cannot run here (``check_feasible``).
    Derived tables come from the cache (``config.run.cache_dir``) when their keys match, else they are built and cached;
    ``table_progress(part_name, i, n)`` reports each DP value table built; ``mesh`` shards the DP sweeps.
    """
    cache = config.run.cache_dir or None
    spec = check_feasible(config)
    tables = load_tables(spec, config.tables, cache)
    model = make_model(spec, tables, config.model)
    progress = None if table_progress is None else (lambda c, i, n: table_progress(spec.part_names[c], i, n))
    planner = load_planner(model, tables, config.dp, cache, progress=progress, name=spec.name, mesh=mesh)
    return Experiment(config=config, spec=spec, tables=tables, model=model, start=make_start_distribution(spec, config.start),
                      planner=planner, net=mace.make_mace(model, spec.n_experts, config.action_filter,
                                                       config.learner.actor_gain))


def read_config(run_dir: str | pathlib.Path) -> TrainConfig:
    """The ``TrainConfig`` a run directory was written with; refused with the reason if missing or unreadable."""
    from fallmace.infra.run import RunError
    from fallmace.learning.training import MACE_RUN

    if not (pathlib.Path(run_dir) / CONFIG_FILE).is_file():
        raise ValueError(f"{run_dir} is not a run directory (no {CONFIG_FILE}); train one with train.py")
    try:  # the run lifecycle's reader: the earlier layouts migrated, the fields added later at their defaults
        return MACE_RUN.read_config(pathlib.Path(run_dir))
    except RunError as e:
        raise ValueError(str(e).replace("not a valid mace run config", "not a valid run config")) from None


@dataclasses.dataclass(frozen=True, eq=False)
class TrainedRun:
    """A finished run: its directory, its experiment and the policy's parameters (``policy.npz``)."""

    run_dir: pathlib.Path
    experiment: Experiment
    params: dict


def load_run(run_dir: str | pathlib.Path, cache_dir: str | None = None) -> TrainedRun:
    """Rebuild a finished run from ``config.json`` and ``policy.npz``; refuse a directory that is not one, or a policy
    exported for another robot or another action filter. ``cache_dir`` overrides the run's cache of derived data."""
    run_dir = pathlib.Path(run_dir)
    config = read_config(run_dir)
    if not (run_dir / POLICY_FILE).is_file():
        raise ValueError(f"{run_dir} holds no {POLICY_FILE} "
                         f"(the run has not finished; continue it with train.py --resume {run_dir})")
    if cache_dir is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, cache_dir=cache_dir))
    exp = build_experiment(config)
    return TrainedRun(run_dir=run_dir, experiment=exp, params=load_policy(run_dir / POLICY_FILE, exp))


EXPORTED_BEFORE_REFINE = {"refine_window": 0.0, "refine_n": 5}
"""The action filter's refinement fields as an export made before them reads them: no refinement."""


def load_policy(path: str | pathlib.Path, exp: Experiment) -> dict:
    """The network parameters of a policy export for ``exp``'s network; refused if exported for another robot or
    another action filter."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"no policy export {path}")
    params, meta = load_exported_params(path)
    if meta["robot"] != exp.spec.name or meta["parts"] != list(exp.spec.part_names):
        raise ValueError(f"{path} was exported for robot {meta['robot']!r} with parts {meta['parts']}, "
                         f"not {exp.spec.name!r} with {list(exp.spec.part_names)}")
    exported = EXPORTED_BEFORE_REFINE | meta["action_filter"]  # exports before the refinement: none
    if exported != dataclasses.asdict(exp.config.action_filter):
        raise ValueError(f"{path} was exported with action filter {exported}, but the run's "
                         f"{CONFIG_FILE} says {dataclasses.asdict(exp.config.action_filter)}")
    if float(meta.get("actor_gain", 1.0)) != exp.config.learner.actor_gain:  # exports before the field: 1
        raise ValueError(f"{path} was exported with actor gain {meta.get('actor_gain', 1.0)}, but the run's "
                         f"{CONFIG_FILE} says {exp.config.learner.actor_gain}")
    return jax.tree.map(jax.numpy.asarray, params)

