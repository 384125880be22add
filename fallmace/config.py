"""Frozen configuration dataclasses. Defaults are the papers' settings (``docs/model.md``, ``docs/training.md``).

Each field's docstring is its ``--help`` text. A config validates when it is
built (``__post_init__`` calls ``validate()``): a value outside its allowed
range is refused with a message that names the field and the range.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Annotated, Literal, get_args

from tyro.conf import OmitArgPrefixes, Positional

from fallmace import paper

BATCH_POSITION_RTOL = 0.02
"""Relative margin within which two figures of batched falls (a controller's mean max impulse, a candidate's cost)
count as equal when comparing controllers or candidates. The same fall under the same controller at two rows of one
batch can differ by rounding: XLA's vectorised loops treat rows by where they sit (a full SIMD block or the
remainder), differently on different CPUs, and a fall amplifies the rounding (docs/reflex.md, "Batch position")."""


def _check(cls_name: str, field: str, value: float, lo: float, hi: float, *, lo_open=False, hi_open=False) -> None:
    bad = (
        not math.isfinite(value)
        or (value <= lo if lo_open else value < lo)
        or (value >= hi if hi_open else value > hi)
    )
    if bad:
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        raise ValueError(f"{cls_name}.{field} must be in {left}{lo}, {hi}{right}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The abstract pendulum-and-stopper model (Ha & Liu 2015; ``docs/model.md``)."""

    gravity: float = 9.8
    """Gravitational acceleration g (m/s^2)."""
    dt: float = 0.005
    """Integrator step (s); a phase of duration delta takes floor(delta/dt) steps and one fractional step."""
    integrator: Literal["euler", "rk4"] = "euler"
    """Integrator of the contact phase: explicit Euler (the papers' reference) or RK4."""
    rdot_max: float = 0.03
    """Largest rod speed command |rdot1^d| (m/s); the 2015 text says 0.03, its code used 0.01."""
    delta_min: float = 0.005
    """Shortest contact phase delta (s)."""
    delta_max: float = 1.0
    """Longest contact phase delta (s)."""
    reach_rate: float = 1.57
    """Reachability: |theta2 - theta2_hat| must stay below (t + delta) * reach_rate (rad/s)."""
    min_rod_length: float = 0.02
    """A phase whose rod would shrink below this length (m) is infeasible."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> ModelConfig:
        n = type(self).__name__
        _check(n, "gravity", self.gravity, 0.0, 100.0, lo_open=True)
        _check(n, "dt", self.dt, 0.0, 0.1, lo_open=True)
        if self.integrator not in ("euler", "rk4"):
            raise ValueError(f"{n}.integrator must be 'euler' or 'rk4'; got {self.integrator!r}")
        _check(n, "rdot_max", self.rdot_max, 0.0, 1.0)
        _check(n, "delta_min", self.delta_min, 0.0, self.delta_max, lo_open=True)
        _check(n, "delta_max", self.delta_max, self.delta_min, 10.0)
        _check(n, "reach_rate", self.reach_rate, 0.0, 100.0, lo_open=True)
        _check(n, "min_rod_length", self.min_rod_length, 0.0, 1.0, lo_open=True)
        return self


@dataclasses.dataclass(frozen=True)
class TableConfig:
    """Kinematic feasibility tables: occupancy grids over (r1, r2, theta2) per contact-graph edge."""

    n_samples: int = 10_000
    """Random poses drawn to fill the tables."""
    seed: int = 0
    """Seed of the pose sampler."""
    r_min: float | None = None
    """Lower edge of the r1 and r2 axes (m); default the robot's (robot.toml's [feasibility] r_range, 0.05 m)."""
    r_max: float | None = None
    """Upper edge of the r1 and r2 axes (m); default the robot's (robot.toml's [feasibility] r_range, 0.20 m)."""
    r_bins: int = 30
    """Bins of the r1 and r2 axes."""
    theta2_min: float = 0.0
    """Lower edge of the theta2 axis (rad)."""
    theta2_max: float = 3.0
    """Upper edge of the theta2 axis (rad)."""
    theta2_bins: int = 30
    """Bins of the theta2 axis."""
    dilation: int = 1
    """Cells by which each table's occupied set is grown along every axis (0: the raw samples, as in 2015).
    10 000 poses leave holes between reachable cells; a continuous policy cannot steer around them."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> TableConfig:
        n = type(self).__name__
        _check(n, "n_samples", self.n_samples, 1, 10_000_000)
        if self.r_min is not None:
            _check(n, "r_min", self.r_min, 0.0, 10.0 if self.r_max is None else self.r_max, hi_open=True)
        if self.r_max is not None:
            _check(n, "r_max", self.r_max, 0.0 if self.r_min is None else self.r_min, 10.0, lo_open=True)
        _check(n, "r_bins", self.r_bins, 1, 1000)
        _check(n, "theta2_min", self.theta2_min, 0.0, self.theta2_max, hi_open=True)
        _check(n, "theta2_max", self.theta2_max, self.theta2_min, math.pi, lo_open=True)
        _check(n, "theta2_bins", self.theta2_bins, 1, 1000)
        _check(n, "dilation", self.dilation, 0, 10)
        return self

    def with_r_range(self, r_range: tuple[float, float]) -> TableConfig:
        """This config with the r axes' unset edges taken from ``r_range`` (m), the robot's."""
        lo = r_range[0] if self.r_min is None else self.r_min
        hi = r_range[1] if self.r_max is None else self.r_max
        if not lo < hi:
            raise ValueError(f"TableConfig: the r axes' edges must satisfy r_min < r_max; got [{lo}, {hi}] m")
        return dataclasses.replace(self, r_min=lo, r_max=hi)


@dataclasses.dataclass(frozen=True)
class StartConfig:
    """The initial-state distribution N0 (the state just after the push)."""

    theta1_std: float = 0.02
    """Gaussian spread of theta1 around the stance's value (rad)."""
    r1_std: float = 0.005
    """Gaussian spread of r1 around the stance's value (m)."""
    dtheta1_mean: float = 2.0
    """Mean initial angular velocity (rad/s), before clipping to the stance's range."""
    dtheta1_std: float = 1.0
    """Standard deviation of the initial angular velocity (rad/s)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> StartConfig:
        n = type(self).__name__
        _check(n, "theta1_std", self.theta1_std, 0.0, 1.0)
        _check(n, "r1_std", self.r1_std, 0.0, 0.1)
        _check(n, "dtheta1_mean", self.dtheta1_mean, 0.0, 50.0)
        _check(n, "dtheta1_std", self.dtheta1_std, 0.0, 50.0)
        return self


@dataclasses.dataclass(frozen=True)
class DPConfig:
    """The DP grid-search planner (Ha & Liu 2015): action grid, value-table grid, batching."""

    n_rdot: int = 21
    """Values of the rod speed command rdot1^d, evenly over [-rdot_max, rdot_max] (2015: 21)."""
    n_theta2: int = 21
    """Values of the stopper angle theta2, evenly over each edge's range (2015: 21). Delta takes every integrator step."""
    n_theta1: int = 64
    """Value-table points along theta1, evenly over [-pi/2, pi/2]."""
    n_dtheta1: int = 61
    """Value-table points along dtheta1 over [0, dtheta1_max], quadratically spaced (finer near 0)."""
    n_r1: int = 9
    """Value-table points along r1, evenly over the kinematic tables' r range."""
    dtheta1_max: float = 30.0
    """Top of the dtheta1 axis (rad/s); faster states are looked up at this value (clamped)."""
    batch: int = 512
    """States searched at once (memory grows as batch x n_rdot x successors x n_theta2)."""
    table_method: Literal["landing", "exact"] = "landing"
    """How grid values are filled: 'exact' searches every grid state like a query (exact at the grid
    points, slow on a CPU); 'landing' first tabulates the best landing at each grid state and rod
    speed, then interpolates it along each phase (much faster, slightly less exact)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> DPConfig:
        n = type(self).__name__
        for field, lo in (("n_rdot", 1), ("n_theta2", 1), ("n_theta1", 2), ("n_dtheta1", 2), ("n_r1", 2), ("batch", 1)):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{n}.{field} must be an integer >= {lo}; got {value!r}")
            _check(n, field, value, lo, 100_000)
        _check(n, "dtheta1_max", self.dtheta1_max, 0.0, 1000.0, lo_open=True)
        if self.table_method not in ("landing", "exact"):
            raise ValueError(f"{n}.table_method must be 'landing' or 'exact'; got {self.table_method!r}")
        return self


@dataclasses.dataclass(frozen=True)
class ActionFilterConfig:
    """The policy's action filter: an infeasible action becomes the nearest feasible one on a local grid.

    The DP's best actions lie on the edge of the kinematic tables, where an
    actor's small regression error makes a contact infeasible (the body then
    falls on with no stopper). The filter tries a grid of (theta2, delta) around
    the actor's action (rdot kept) and takes the feasible candidate nearest to it
    in box-normalised distance; a feasible action is kept as it is.
    """

    window: float = 0.1
    """Half-width of the candidate grid as a fraction of each action's range; 0 turns the filter off."""
    n_theta2: int = 21
    """theta2 candidates across the window (odd, so that the actor's own action is one)."""
    n_delta: int = 11
    """delta candidates across the window (odd)."""
    fallback: bool = True
    """At a greedy query (evaluation, the full body, deployment), when the chosen expert's filtered action ends the
    fall on the torso in the abstract model (infeasible, or the body lies flat before it lands), take the
    best-valued successor whose filtered action does not (none: keep the choice). Training's rollouts never fall back."""
    refine_window: float = 0.05
    """Half-width (a fraction of each action's range) of the query's local refinement; 0: none. At a greedy query
    the final action gives way to the best of a refine_n x refine_n grid of (theta2, delta) around it (rdot kept),
    each candidate scored by its one contact phase in the abstract model: its reward where that contact ends the
    fall, else min(reward, max_j V_j(s')) (the rescue's score; unsafe candidates never win). The action itself is
    the middle candidate and stands unless another scores higher. Not the paper's: a documented extension for the
    landing from two feet (docs/training.md, "Per stance"). Training's rollouts never refine."""
    refine_n: int = 5
    """Candidates per axis of the refinement's grid (odd, so that the action itself is one)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> ActionFilterConfig:
        n = type(self).__name__
        _check(n, "window", self.window, 0.0, 1.0)
        _check(n, "refine_window", self.refine_window, 0.0, 1.0)
        for field in ("n_theta2", "n_delta", "refine_n"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1 or value > 201 or value % 2 == 0:
                raise ValueError(f"{n}.{field} must be an odd integer in [1, 201]; got {value!r}")
        return self


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """MACE training (Kumar, Ha & Liu 2017, Algorithm 1; ``docs/training.md``)."""

    iterations: int = 1000
    """Training iterations."""
    rollouts: int = 10
    """K: falls rolled out from N0 per iteration."""
    critic_updates: int = 100
    """Critic minibatch updates per iteration."""
    actor_updates: int = 100
    """Actor minibatch updates per iteration."""
    minibatch: int = 32
    """Tuples per minibatch."""
    buffer_size: int = 50_000
    """Replay buffer capacity (tuples); the DP tuples seed it."""
    learning_rate: float = 1e-4
    """Adam step size of critics and actors."""
    discount: float = 0.9
    """gamma in y = min(r, gamma max_j V_j(s'))."""
    target_every: int = 500
    """Critic updates between copies into the target critics."""
    temperature_start: float = 5.0
    """Boltzmann temperature of expert selection at iteration 0."""
    temperature_floor: float = 0.05
    """Temperature after the anneal."""
    anneal_iterations: int = 250
    """Iterations over which the temperature falls linearly to the floor."""
    action_noise: float = 0.2
    """Gaussian exploration noise on the chosen actor's output, as a fraction of each action's range."""
    actor_gain: float = 1.15
    """g of the actors' squash into each expert's box, lo + clip((g tanh(z) + 1) / 2, 0, 1) (hi - lo): 1 is the
    plain tanh squash, which reaches the box's faces only as z runs to infinity, so CACLA's regression falls short
    of the DP's actions on a face (the rod speed at its limit, from two feet; docs/training.md, "Per stance"); g > 1
    reaches them at a finite output. Not the paper's (which gives no squash); a documented extension."""
    eval_every: int = 25
    """Iterations between evaluations of the greedy policy on the fixed evaluation states."""
    eval_states: int = 100
    """Fixed evaluation states (drawn with the evaluation seed) for the training curve."""
    checkpoint_every: int = 100
    """Iterations between checkpoints (one is always written at the end)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> LearnerConfig:
        n = type(self).__name__
        for field in ("iterations", "rollouts", "critic_updates", "actor_updates", "minibatch", "buffer_size",
                      "target_every", "anneal_iterations", "eval_every", "eval_states", "checkpoint_every"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool):
                raise ValueError(f"{n}.{field} must be an integer; got {value!r}")
            _check(n, field, value, 0 if field.endswith("updates") else 1, 100_000_000)
        _check(n, "learning_rate", self.learning_rate, 0.0, 1.0, lo_open=True)
        _check(n, "discount", self.discount, 0.0, 1.0, lo_open=True)
        _check(n, "temperature_start", self.temperature_start, 0.0, 1e6, lo_open=True)
        _check(n, "temperature_floor", self.temperature_floor, 0.0, self.temperature_start, lo_open=True)
        _check(n, "action_noise", self.action_noise, 0.0, 10.0)
        _check(n, "actor_gain", self.actor_gain, 1.0, 2.0)
        return self


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Where a run writes, whether it resumes, where its cache is and whether it shows progress: what every trainer's
    run has (``infra.run``) and no part of what it trains (its identity). Its flags carry no prefix (``--out-dir``)."""

    out_dir: pathlib.Path = pathlib.Path("runs")
    """Parent directory of the run directories."""
    run_name: str = ""
    """Run directory name under out_dir (default: a timestamp, after the trainer's prefix)."""
    resume: str = ""
    """A run directory to continue from its last checkpoint, as its config.json says; beside it only the trainer's
    resumable fields (its iteration count), --cache-dir and --[no-]progress may be given, other flags are refused."""
    cache_dir: str = ""
    """Cache of derived robot tables (default: the cache root, $FALLMACE_CACHE or ~/.cache/fallmace, whose jax/ holds
    JAX's compiled code)."""
    progress: bool = True
    """Show a progress bar."""


RUN_FIELDS = tuple(f.name for f in dataclasses.fields(RunConfig))
"""The fields that configs written before ``RunConfig`` held at their top (their migration moves them)."""
RunFields = Annotated[RunConfig, OmitArgPrefixes]
"""How a trainer's config nests ``RunConfig``: its flags without the ``run.`` prefix."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole training run: the robot, the seeds, the sizes of the fixed sets, every section above, where it writes."""

    robot: str = "bioloidgp"
    """Robot: a folder name under fallmace/robots/ or a path to a robot folder."""
    seed: int = 0
    """Seed of the run (initial states, DP experience, network, exploration)."""
    seeds: int = 1
    """Independent policies trained in one vmapped run (seeds seed, seed+1, ...; they share the DP experience).
    policy.npz is the first; policy_seed{S}.npz each; summary.json reports their spread."""
    n_tuples: int = 5000
    """DP transition tuples (s, a, s', r, c, done) seeding the replay buffer (the paper: 5000)."""
    n_test: int = 1000
    """Held-out states of N0 for the final policy-against-DP comparison."""
    run: RunFields = RunConfig()
    """Where the run writes (``--out-dir``, ``--run-name``), ``--resume`` (beside it only --learner.iterations,
    --cache-dir and --[no-]progress), ``--cache-dir``, ``--[no-]progress``."""
    learner: LearnerConfig = LearnerConfig()
    action_filter: ActionFilterConfig = ActionFilterConfig()
    dp: DPConfig = DPConfig()
    model: ModelConfig = ModelConfig()
    tables: TableConfig = TableConfig()
    start: StartConfig = StartConfig()

    def __post_init__(self):
        self.validate()

    def validate(self) -> TrainConfig:
        for name, lo, hi in (("n_tuples", 1, 10_000_000), ("n_test", 1, 10_000_000), ("seeds", 1, 4096), ("seed", 0, 2**31 - 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
                raise ValueError(f"TrainConfig.{name} must be an integer in [{lo}, {hi}]; got {value!r}")
        return self


PRESETS = {
    "paper": ("the papers' settings (default)", TrainConfig()),
    "quick": ("a smoke run: coarse DP, 500 tuples, 20 iterations, 100 test states",
              TrainConfig(n_tuples=500, n_test=100, tables=TableConfig(n_samples=2000),
                          dp=DPConfig(n_rdot=5, n_theta2=7, n_theta1=16, n_dtheta1=15, n_r1=5, batch=128),
                          learner=LearnerConfig(iterations=20, eval_every=10, eval_states=50, checkpoint_every=10))),
}
"""``fallmace train``'s ``--preset`` choices: (description, config)."""


Impl = Literal["auto", "jax", "warp"]
"""MJX's backends (``PhysicsConfig.impl``); ``auto`` picks one for the machine (``auto_impl``)."""


def auto_impl() -> str:
    """The backend ``impl="auto"`` runs on this machine: ``warp`` where JAX's default device is a GPU and warp-lang is
    installed (4.4x the JAX backend's physics steps/s and 3.7x its PPO env steps/s on an H100, BENCHMARKS.md), else
    ``jax`` (on the CPU the JAX backend is the faster one)."""
    import importlib.util

    import jax

    return "warp" if jax.default_backend() == "gpu" and importlib.util.find_spec("warp") is not None else "jax"


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """The simulator of the batched falls (MJX) and its options."""

    impl: Impl = "auto"
    """MJX's backend: ``jax`` (XLA, any device), ``warp`` (MuJoCo Warp's kernels through MJX, for NVIDIA GPUs; also
    runs on the CPU; needs the extra ``fallmace[warp]``), or ``auto``: Warp on a GPU where it is installed, else JAX
    (``auto_impl``; a run writes the backend it ran on)."""
    timestep: float = 0.0
    """Physics time step (s); 0 keeps the robot's MJCF (1 ms for both robots shipped)."""
    iterations: int = 0
    """Constraint-solver iterations; 0 keeps the MJCF's (4)."""
    ls_iterations: int = 0
    """Line-search iterations of the solver; 0 keeps the MJCF's (8)."""
    max_worlds: int = 16384
    """Warp only: the largest batch one rollout runs; its contact buffers (shared by all worlds) are sized for this many
    falls with every floor contact at once."""
    mujoco_implicit: bool = True
    """JAX only: integrate ``implicitfast`` as MuJoCo (and Warp) do, leaving a force-clamped actuator's velocity gain
    out of the implicit damping. MJX's JAX step keeps it, which damps the saturated servos and makes the falls about
    6% softer than MuJoCo's (docs/body.md, "MJX against CPU MuJoCo"); off: MJX's own step, the simulator of the runs
    made before 2026-12-24 (``LEGACY_PHYSICS``)."""

    def __post_init__(self):
        if self.impl not in get_args(Impl):
            raise ValueError(f"PhysicsConfig.impl must be one of {', '.join(get_args(Impl))}; got {self.impl!r}")
        _check("PhysicsConfig", "timestep", self.timestep, 0.0, 0.01)
        _check("PhysicsConfig", "iterations", self.iterations, 0, 1000)
        _check("PhysicsConfig", "ls_iterations", self.ls_iterations, 0, 1000)
        _check("PhysicsConfig", "max_worlds", self.max_worlds, 1, 1 << 20)

    def resolved(self) -> PhysicsConfig:
        """This config with ``auto`` replaced by the backend it runs on here."""
        return self if self.impl != "auto" else dataclasses.replace(self, impl=auto_impl())


LEGACY_PHYSICS = PhysicsConfig(impl="jax", mujoco_implicit=False)
"""The simulator of every run made before ``PhysicsConfig`` existed: MJX's JAX backend and its own step (a config
without the field reads it as this)."""


def resolve_physics(config):
    """``config`` (a frozen dataclass) with every ``PhysicsConfig`` in it resolved (``PhysicsConfig.resolved``): what
    a run writes as its config, so that it names the backend it ran on."""
    if isinstance(config, PhysicsConfig):
        return config.resolved()
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return config
    changed = {}
    for f in dataclasses.fields(config):
        v = getattr(config, f.name)
        r = resolve_physics(v)
        if r is not v:
            changed[f.name] = r
    return dataclasses.replace(config, **changed) if changed else config


@dataclasses.dataclass(frozen=True)
class FallCostConfig:
    """What a full-body fall costs beyond its max 20 ms impulse (N s): PPO's reward (``rl.env``, ``EnvConfig.cost``)
    and the reflex search's cost (``reflex.search.cost``, ``ReflexConfig.cost``) add the same terms."""

    tumble_penalty: float = 0.0
    """Cost (N s) of a fall that goes over the head: the torso past upside down (``rollout.tumbled``)."""
    head_weight: float = 0.0
    """Cost (N s per G) of the head's peak acceleration."""
    head_contact_weight: float = 0.0
    """Cost (N s per N s) of the head part's floor contact (robot.toml's "head": the head and chest on the
    BioloidGP): its largest 20 ms impulse window, added to the whole body's max impulse that already counts it
    once. A fall that ends on the head or the torso is a failed fall, however soft."""
    head_touch_penalty: float = 0.0
    """Cost (N s) of a fall whose head part touches the floor at all, charged once at its first contact: the
    evaluation's "head or chest on the floor" count, which ``head_contact_weight`` charges only by the impulse (a
    torso laid down softly costs it almost nothing)."""
    pitch_limit: float = math.pi
    """Torso pitch (rad, from upright, forward positive; ``rollout.FallSim.max_pitch``) past which ``pitch_weight``
    charges (pi: upside down, ``rollout.TUMBLE_PITCH``)."""
    pitch_weight: float = 0.0
    """Cost (N s per rad) of the torso's largest pitch past ``pitch_limit``: a dense lead-up to ``tumble_penalty``,
    which charges only once the fall has gone over the head (a fall that lands with the hips high and the torso past
    150 degrees, 2.62 rad, is one small push from it)."""
    tilt_limit: float = math.pi
    """Torso tilt (rad, the angle between its up axis and the vertical, about any horizontal axis;
    ``rollout.FallSim.max_tilt``, past pi once it has turned through upside down) past which ``tilt_weight``
    charges: the pitch cost for falls in every direction, sideways rolls included."""
    tilt_weight: float = 0.0
    """Cost (N s per rad) of the torso's largest tilt past ``tilt_limit``."""

    def __post_init__(self):
        n = type(self).__name__
        _check(n, "tumble_penalty", self.tumble_penalty, 0.0, 100.0)
        _check(n, "head_weight", self.head_weight, 0.0, 10.0)
        _check(n, "head_contact_weight", self.head_contact_weight, 0.0, 100.0)
        _check(n, "head_touch_penalty", self.head_touch_penalty, 0.0, 100.0)
        _check(n, "pitch_limit", self.pitch_limit, 0.0, 2 * math.pi)
        _check(n, "pitch_weight", self.pitch_weight, 0.0, 100.0)
        _check(n, "tilt_limit", self.tilt_limit, 0.0, 2 * math.pi)
        _check(n, "tilt_weight", self.tilt_weight, 0.0, 100.0)


FALL_COST_FIELDS = tuple(f.name for f in dataclasses.fields(FallCostConfig))
"""The fields that configs written before ``FallCostConfig`` held at their top (their migration moves them)."""


def nest_fields(data: dict, fields: tuple[str, ...], into: str) -> dict:
    """A config dict (JSON) of an earlier layout with ``fields`` moved from its top into the object ``into`` (the
    migration of a config.json written before those fields were nested); a dict already nested is returned as is."""
    if not isinstance(data, dict) or into in data or not any(f in data for f in fields):
        return data
    out = {k: v for k, v in data.items() if k not in fields}
    out[into] = {f: data[f] for f in fields if f in data}
    return out


@dataclasses.dataclass(frozen=True)
class RandomFallsConfig:
    """Randomised full-body falls (``body.falls.random_starts``): stance, push, push point and pose all jittered."""

    push_min: float = 1.0
    """Smallest push (N), along the robot's forward axis at the back of the torso, times the robot's push_scale."""
    push_max: float = 8.0
    """Largest push (N), times the robot's push_scale."""
    push_s_min: float = 0.05
    """Shortest push (s)."""
    push_s_max: float = 0.15
    """Longest push (s); every fall's pose is held until then."""
    push_offset_m: float = 0.01
    """Standard deviation of the push point's offset from the push site, per world axis (m)."""
    joint_sigma: float = 0.02
    """Standard deviation of the stance's actuated joint angles (rad)."""
    push_angle_max: float = 0.0
    """Half-width of the push direction's range about the forward axis (rad, uniform): 0 forward pushes only, pi
    pushes from every horizontal direction."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> RandomFallsConfig:
        n = type(self).__name__
        _check(n, "push_min", self.push_min, 0.0, 100.0)
        _check(n, "push_max", self.push_max, self.push_min, 100.0)
        _check(n, "push_s_min", self.push_s_min, 0.001, 1.0)
        _check(n, "push_s_max", self.push_s_max, self.push_s_min, 1.0)
        _check(n, "push_offset_m", self.push_offset_m, 0.0, 0.1)
        _check(n, "joint_sigma", self.joint_sigma, 0.0, 0.5)
        _check(n, "push_angle_max", self.push_angle_max, 0.0, math.pi)
        return self


@dataclasses.dataclass(frozen=True)
class DynamicsConfig:
    """Per-fall perturbations of the robot's dynamics (``body.dynamics``), for training and evaluating against a robot
    that is not its MJCF. Every range is uniform and drawn per fall; 0 (the default) leaves that part as the MJCF
    has it. ``ROBUST_DYNAMICS`` holds the ranges of the robustness evaluation."""

    mass: float = 0.0
    """Each body's mass and inertia scaled by a factor in [1 - mass, 1 + mass] (the whole robot's weight follows)."""
    torso_com_m: float = 0.0
    """The torso's centre of mass moved by up to this much along each axis (m)."""
    friction_min: float = 0.0
    """Smallest sliding friction coefficient of every contact (0 with friction_max 0: the MJCF's)."""
    friction_max: float = 0.0
    """Largest sliding friction coefficient of every contact."""
    gain: float = 0.0
    """Each actuator's position gain kp scaled by a factor in [1 - gain, 1 + gain]."""
    damping: float = 0.0
    """Each joint's damping scaled by a factor in [1 - damping, 1 + damping]."""
    armature: float = 0.0
    """Each joint's armature (reflected rotor inertia) scaled by a factor in [1 - armature, 1 + armature]."""
    delay_s_max: float = 0.0
    """The actuators receive every target up to this late (s, whole physics steps; 0: at once)."""

    def __post_init__(self):
        n = type(self).__name__
        for f in ("mass", "gain", "damping", "armature"):
            _check(n, f, getattr(self, f), 0.0, 0.9)
        _check(n, "torso_com_m", self.torso_com_m, 0.0, 0.1)
        _check(n, "friction_min", self.friction_min, 0.0, 5.0)
        _check(n, "friction_max", self.friction_max, self.friction_min, 5.0)
        if self.friction_max > 0 and self.friction_min <= 0:
            raise ValueError(f"{n}.friction_min must be > 0 where friction_max is set; got {self.friction_min!r}")
        _check(n, "delay_s_max", self.delay_s_max, 0.0, 0.2)

    @property
    def active(self) -> bool:
        """Whether any part of the dynamics is perturbed."""
        return self != DynamicsConfig()


ROBUST_DYNAMICS = DynamicsConfig(mass=0.15, torso_com_m=0.01, friction_min=0.5, friction_max=1.2, gain=0.25,
                                 damping=0.3, armature=0.3, delay_s_max=0.02)
"""The robustness ranges: link masses ±15%, the torso's COM ±1 cm, friction 0.5–1.2, actuator gains ±25%, joint
damping and armature ±30%, an action delay of 0–20 ms (the ranges of recent learned-falling work; docs/body.md)."""


JointFilterFrom = Literal["landing", "onset"]
"""When the joint-space policy's target filter starts (``EvalConfig.joint_filter_from``)."""


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """``fallmace eval``: what to evaluate of a finished run, and where to write it."""

    run_dir: Positional[pathlib.Path]
    """A run directory of any kind: a MACE run (``fallmace train``: config.json and policy.npz; the abstract
    evaluation, and with --full-body the full robot), or a PPO or reflex run (``fallmace ppo``, ``fallmace reflex``,
    ``fallmace merge-reflex``: with --full-body, its controller beside Unplanned)."""
    out: str = ""
    """Output directory (default: RUN_DIR/eval)."""
    states: str = ""
    """An .npz of initial states to evaluate instead of N0 (format in the description above)."""
    n_cases: int = 1000
    """Held-out states drawn from N0 when no --states file is given."""
    seed: int = paper.TEST_SEED
    """Seed of the held-out states (``fallmace train``'s final comparison uses 2018, its training curve 2017)."""
    stance_cases: int = 1000
    """Held-out states drawn from each stance alone (N0's spread about it, seed ``seed``) for the tail table: the
    share of the policy's and the DP's falls that end on the torso, per stance (tail.csv); 0 skips it."""
    sweep: bool = False
    """Also sweep stance x initial angular velocity (sweep.csv, sweep.png)."""
    sweep_dtheta1: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
    """Initial angular velocities of the sweep (rad/s), a push-magnitude proxy."""
    sweep_states: int = 100
    """Falls per sweep cell (the stance's N0 spread in theta1 and r1 at a fixed angular velocity)."""
    full_body: bool = False
    """Also evaluate in MJX on the full robot: stance x push under Unplanned, DP and the policy (full_body/)."""
    physics: PhysicsConfig = PhysicsConfig()
    """The simulator of the full-body falls (MJX's backend, time step, solver iterations; docs/body.md, "Physics")."""
    pushes: tuple[float, ...] = ()
    """Pushes of the full-body sweep (N, on the back of the torso for 0.1 s); default 1, 2, ..., 8 N times the
    robot's push_scale (robot.toml; the BioloidGP's 1)."""
    finetuned: str = ""
    """A fine-tuned run directory (``fallmace finetune``'s output) whose policy the full-body evaluation runs beside the
    abstract-only one (default: RUN_DIR/finetune where it holds a policy.npz; 'none': skip)."""
    joint_policy: str = ""
    """A joint-space policy that the full-body evaluation runs as a further controller: a run directory of
    ``fallmace ppo`` (its joint_policy.npz), such a file, or 'robot' / 'robot:any' for the PPO policies that the robot
    folder ships (trained on forward pushes / on pushes from every direction)."""
    joint_guards: bool = True
    """Run the joint-space policy with its guards, as a robot runs it (docs/rl.md, "Guards"): the stance held until
    the torso has tilted joint_onset_deg from it, the targets low-passed (joint_filter_tau_s) from joint_filter_from
    on, and the policy's last targets from its training horizon on; --no-joint-guards: the policy as trained, acting
    from the push's end to the fall's."""
    joint_onset_deg: float = 5.0
    """The onset guard: the torso's tilt from its stance (deg, in any direction) at which the joint-space policy
    starts to act."""
    joint_filter_tau_s: float = 0.15
    """The target filter: time constant (s) of the low-pass filter on the joint-space policy's targets (0: none)."""
    joint_filter_from: JointFilterFrom = "landing"
    """When the target filter starts: landing (once a part other than a foot is the current contact) or onset
    (with the policy's first query: lower head peaks, more impulse and chest landings; docs/rl.md)."""
    controllers: str = ""
    """The full-body controllers, comma-separated, in their order (default: the run's own and Unplanned; a MACE run's
    with --finetuned, --joint-policy and --reflex): unplanned, dp, mace, finetuned[:DIR], ppo:RUN, reflex:RUN (RUN a
    run directory, its export, or robot / robot:any for the robot folder's own; fallmace.evaluation.controllers)."""
    reflex: str = ""
    """A fall reflex that the full-body evaluation runs as a further controller: a ``fallmace reflex`` or
    ``fallmace merge-reflex`` run directory, its reflex.npz, or "robot": the reflex the robot folder ships
    (robots/<name>/reflex.npz)."""
    random_falls: int = 0
    """Also this many randomised full-body falls (random_falls.csv; 1000 in docs/finetune.md, on a GPU)."""
    random_seed: int = paper.TEST_SEED
    """Seed of the randomised falls."""
    random: RandomFallsConfig = RandomFallsConfig()
    dynamics: DynamicsConfig = DynamicsConfig()
    """Each randomised fall on a robot whose dynamics are perturbed (``body.dynamics``), the same robots for every
    controller: --dynamics.mass 0.15 and the other ranges one by one, or --robust-dynamics for them all."""
    robust_dynamics: bool = False
    """The randomised falls on robots perturbed at ``ROBUST_DYNAMICS``'s ranges (masses ±15%, the torso's COM ±1 cm,
    friction 0.5–1.2, gains ±25%, damping and armature ±30%, a delay of 0–20 ms); not beside --dynamics.*."""
    obs_noise: float = 0.0
    """Standard deviation of Gaussian noise on what the joint-space policies sense, at every query of every fall
    (``EnvConfig.obs_noise``'s entries and units: 0.02 is 1.1° on an encoder, 0.2 rad/s on the gyro); 0: none."""
    settle: Literal["stance", "hold", "arms", "legs"] = "stance"
    """The planning controllers' pose where no contact is being prepared (after DP's plan, or where the abstract
    model ended the policy's fall): back to the starting pose, hold the last IK pose (the 2017 controller), or back
    to the starting pose for the arms or the legs only (docs/body.md)."""
    last_parts: tuple[str, ...] = ()
    """Body parts after whose landing the planning controllers prepare no further contact (e.g. hands: no roll
    over the head is planned after the hands), whatever the abstract model plans beyond them."""
    fall_duration_s: float = 1.5
    """Length of every full-body fall from the push's start (s). Longer (e.g. 4) checks that a fall which comes to
    rest in an unusual pose, such as near upside down, stays there: tumbles and impulses are measured to its end."""
    render: bool = True
    """Render filmstrips of the 2017 cases (needs MUJOCO_GL=egl or osmesa; skipped with a message otherwise)."""
    timing_repeats: int = 50
    """Repeats of the single-state query timings (the median is reported)."""
    time_tables: bool = True
    """Rebuild the DP tables once, uncached, to report dp_tables_s."""
    cache_dir: str = ""
    """Cache of derived robot tables (default: the cache root, $FALLMACE_CACHE or ~/.cache/fallmace, whose jax/ holds
    JAX's compiled code)."""

    @property
    def random_dynamics(self) -> DynamicsConfig:
        """The randomised falls' perturbed dynamics (``robust_dynamics`` or ``dynamics``)."""
        return ROBUST_DYNAMICS if self.robust_dynamics else self.dynamics

    def __post_init__(self):
        self.validate()

    def validate(self) -> EvalConfig:
        for name, lo in (("n_cases", 1), ("stance_cases", 0), ("sweep_states", 1), ("timing_repeats", 1), ("random_falls", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or not lo <= value <= 10_000_000:
                raise ValueError(f"EvalConfig.{name} must be an integer in [{lo}, 10000000]; got {value!r}")
        _check("EvalConfig", "fall_duration_s", self.fall_duration_s, 0.3, 20.0)
        if self.robust_dynamics and self.dynamics.active:
            raise ValueError("EvalConfig.robust_dynamics sets every --dynamics.* range: give one or the other")
        _check("EvalConfig", "joint_onset_deg", self.joint_onset_deg, 0.0, 45.0)
        _check("EvalConfig", "obs_noise", self.obs_noise, 0.0, 1.0)
        _check("EvalConfig", "joint_filter_tau_s", self.joint_filter_tau_s, 0.0, 10.0)
        if self.joint_filter_from not in get_args(JointFilterFrom):
            raise ValueError(f"EvalConfig.joint_filter_from must be one of {get_args(JointFilterFrom)}; "
                             f"got {self.joint_filter_from!r}")
        if any(not 0 <= f <= 100 for f in self.pushes):
            raise ValueError(f"EvalConfig.pushes must be forces in [0, 100] N; got {self.pushes!r}")
        if not self.sweep_dtheta1 or any(not 0 < w < 50 for w in self.sweep_dtheta1):
            raise ValueError(f"EvalConfig.sweep_dtheta1 must be values in (0, 50) rad/s; got {self.sweep_dtheta1!r}")
        return self


FINETUNE_LEARNER = LearnerConfig(iterations=30, rollouts=64, buffer_size=20_000, target_every=100, temperature_start=0.02,
                                 temperature_floor=0.02, anneal_iterations=1, action_noise=0.1, eval_every=5,
                                 eval_states=48, checkpoint_every=5)
"""The fine-tuning's Algorithm 1 (docs/finetune.md): 64 full-body falls per iteration, a buffer of full-body
transitions only, a fixed temperature, every 5 iterations a validation and a checkpoint."""


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """``fallmace finetune``: Algorithm 1 continued on full-body falls in MJX, from a trained run's policy
    (``docs/finetune.md``)."""

    run_dir: Positional[pathlib.Path]
    """A run directory written by ``fallmace train`` (config.json and policy.npz)."""
    out: str = ""
    """Output directory (default: RUN_DIR/finetune); it becomes a run directory of its own that ``fallmace eval`` reads."""
    resume: bool = False
    """Continue from the output directory's last checkpoint, as its finetune.json says; beside it only
    --learner.iterations (to train on) and --[no-]progress may be given, other flags are refused."""
    learner: LearnerConfig = FINETUNE_LEARNER
    """Algorithm 1 on MJX falls, as ``LearnerConfig`` means it: ``rollouts`` full-body falls per iteration
    (randomised as ``random`` says), each explored with the Boltzmann expert choice at ``temperature_start`` (fixed:
    the anneal's fields are not used) and ``action_noise``; the updates, buffer, Adam, discount and target copies;
    a validation every ``eval_every`` iterations on ``eval_falls`` falls (``eval_states`` is not used)."""
    random: RandomFallsConfig = RandomFallsConfig()
    settle: Literal["stance", "hold", "arms", "legs"] = "stance"
    """The policy's pose where the abstract model ended the fall (as ``fallmace eval``'s --settle)."""
    duration_s: float = 1.5
    """Length of each fall from the push's start (s)."""
    tumble_impulse: float = 2.1
    """Impulse (N s) that a fall going over the head counts at least, on its last planned contact (the paper's
    Unplanned torso impact in the one-foot 6 N case)."""
    eval_falls: int = 48
    """Validation falls (randomised alike, drawn with ``seed`` + 1): the policy kept is the one with the fewest
    tumbles on them, then the lowest mean max impulse."""
    fixed_falls: bool = False
    """Train on the validation falls themselves, a fixed set explored afresh each iteration (``learner.rollouts``
    must equal ``eval_falls``), instead of fresh randomised falls: fits a policy to given scenarios (and the tiny
    CPU test)."""
    seed: int = 0
    """Seed of the training falls and the exploration."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> FinetuneConfig:
        n = type(self).__name__
        for field, lo in (("eval_falls", 1), ("seed", 0)):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= 2**31 - 1:
                raise ValueError(f"{n}.{field} must be an integer in [{lo}, {2**31 - 1}]; got {value!r}")
        _check(n, "duration_s", self.duration_s, self.random.push_s_max + 0.05, 10.0)
        if self.fixed_falls and self.learner.rollouts != self.eval_falls:
            raise ValueError(f"{n}.fixed_falls trains on the validation falls: learner.rollouts ({self.learner.rollouts}) "
                             f"must equal eval_falls ({self.eval_falls})")
        _check(n, "tumble_impulse", self.tumble_impulse, 0.0, 100.0)
        return self


def migrate_run_fields(data: dict) -> dict:
    """A trainer's config (JSON) written before ``RunConfig`` (2026-12-24): its run fields moved into ``run``."""
    return nest_fields(data, RUN_FIELDS, "run")


FINETUNE_FLAT = {"iterations": "iterations", "falls": "rollouts", "critic_updates": "critic_updates",
                 "actor_updates": "actor_updates", "minibatch": "minibatch", "buffer_size": "buffer_size",
                 "learning_rate": "learning_rate", "discount": "discount", "target_every": "target_every",
                 "action_noise": "action_noise", "eval_every": "eval_every", "checkpoint_every": "checkpoint_every",
                 "temperature": "temperature_start"}
"""The fields a ``FinetuneConfig`` held at its top before it nested ``LearnerConfig`` (2026-12-24), and their names
in ``learner``."""


def migrate_finetune(data: dict) -> dict:
    """A finetune.json (or a checkpoint's identity) of the flat layout in the nested one: the old fields moved into
    ``learner``, the learner's other fields at ``FINETUNE_LEARNER``'s values (a temperature sets start and floor)."""
    if not isinstance(data, dict) or "learner" in data:
        return data
    learner = json.loads(json.dumps(dataclasses.asdict(FINETUNE_LEARNER)))
    out = {k: v for k, v in data.items() if k not in FINETUNE_FLAT}
    for old, new in FINETUNE_FLAT.items():
        if old in data:
            learner[new] = data[old]
    if "temperature" in data:
        learner["temperature_floor"] = data["temperature"]
    out["learner"] = learner
    return out
