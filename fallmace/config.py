"""Frozen configuration dataclasses. Defaults are the papers' settings (DESIGN.md).

Each field's docstring is its ``--help`` text. ``validate()`` refuses values
outside their allowed range with a message that names the field.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal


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
    """The abstract pendulum-and-stopper model (Ha & Liu 2015, DESIGN.md section 2)."""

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

    def validate(self) -> "ModelConfig":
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
    r_min: float = 0.05
    """Lower edge of the r1 and r2 axes (m)."""
    r_max: float = 0.20
    """Upper edge of the r1 and r2 axes (m)."""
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

    def validate(self) -> "TableConfig":
        n = type(self).__name__
        _check(n, "n_samples", self.n_samples, 1, 10_000_000)
        _check(n, "r_min", self.r_min, 0.0, self.r_max, hi_open=True)
        _check(n, "r_max", self.r_max, self.r_min, 10.0, lo_open=True)
        _check(n, "r_bins", self.r_bins, 1, 1000)
        _check(n, "theta2_min", self.theta2_min, 0.0, self.theta2_max, hi_open=True)
        _check(n, "theta2_max", self.theta2_max, self.theta2_min, math.pi, lo_open=True)
        _check(n, "theta2_bins", self.theta2_bins, 1, 1000)
        _check(n, "dilation", self.dilation, 0, 10)
        return self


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

    def validate(self) -> "StartConfig":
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

    def validate(self) -> "DPConfig":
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
class RepairConfig:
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

    def validate(self) -> "RepairConfig":
        n = type(self).__name__
        _check(n, "window", self.window, 0.0, 1.0)
        for field in ("n_theta2", "n_delta"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1 or value > 201 or value % 2 == 0:
                raise ValueError(f"{n}.{field} must be an odd integer in [1, 201]; got {value!r}")
        return self


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """MACE training (Kumar, Ha & Liu 2017, Algorithm 1; DESIGN.md section 4)."""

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
    eval_every: int = 25
    """Iterations between evaluations of the greedy policy on the fixed evaluation states."""
    eval_states: int = 100
    """Fixed evaluation states (drawn with the evaluation seed) for the training curve."""
    checkpoint_every: int = 100
    """Iterations between checkpoints (one is always written at the end)."""

    def validate(self) -> "LearnerConfig":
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
        return self
