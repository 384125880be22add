"""The reflex search's configuration and its presets (frozen, validated when built; the field docstrings are
``fallmace reflex --help``)."""

from __future__ import annotations

import dataclasses

from fallmace.config import FallCostConfig, PhysicsConfig, RandomFallsConfig, RunConfig, RunFields, _check
from fallmace.deploy.reflex import TRIGGERS, stance_triggers


@dataclasses.dataclass(frozen=True)
class ReflexConfig:
    """``fallmace reflex``: a fall reflex per stance learned by the cross-entropy method on batched MJX falls."""

    robot: str = "bioloidgp"
    """Robot: a folder name under fallmace/robots/ or a path to a robot folder."""
    keyframes: int = 2
    """Keyframes of each stance's schedule."""
    trigger: str = "time"
    """What starts each keyframe (``deploy.reflex.TRIGGERS``): "time", delays (s) from the detected onset (open loop);
    "pitch", the torso's pitch (rad) reaching thresholds (the reflex reads how far the fall has gone); or "push",
    times (s) from the push's start, not before the onset (``init_delays`` then count from the push). One name for
    every stance, or one per stance in the robot's stance order, comma-separated (e.g. "pitch,push,push")."""
    iterations: int = 20
    """Cross-entropy iterations."""
    population: int = 64
    """Candidate schedules per stance and iteration."""
    elites: int = 8
    """The cheapest candidates that refit the Gaussian."""
    falls: int = 32
    """Randomised falls per stance and iteration, each run by every candidate."""
    eval_falls: int = 32
    """Validation falls per stance (drawn with ``seed`` + 1, fixed); the schedule kept is the one with the lowest
    validation cost."""
    eval_every: int = 1
    """Iterations between validations of the Gaussian's mean."""
    fixed_falls: bool = False
    """Search on the validation falls themselves (``falls`` must equal ``eval_falls``) instead of fresh randomised
    falls each iteration: fits a reflex to given scenarios (and the tiny CPU test)."""
    init_pose_std: float = 0.6
    """Initial standard deviation of the group offsets (rad)."""
    init_delay_std: float = 0.05
    """Initial standard deviation of the delays (s)."""
    init_delays: tuple[float, ...] = (0.0, 0.1)
    """Initial mean delays (s), one per keyframe (the last value repeats if there are more keyframes); trigger
    "time"."""
    init_pitch: tuple[float, ...] = (0.2, 0.3)
    """Initial mean pitch increments (rad), one per keyframe (the last value repeats); trigger "pitch": keyframe k
    starts at their running sum (0.2 and 0.5 rad: from upright to lying face down is 1.57)."""
    init_pitch_std: float = 0.15
    """Initial standard deviation of the pitch increments (rad); trigger "pitch"."""
    init_from: str = ""
    """A reflex (a fallmace reflex run directory or its reflex.npz) whose schedule is the initial mean, instead of
    no offsets and ``init_delays``: a search that goes on from an earlier one with fresh deviations. It may have
    fewer keyframes: its last one is then repeated, the added ones starting at the configured delays after it."""
    min_std: float = 0.02
    """Floor of every standard deviation (as a fraction of its initial value)."""
    smoothing: float = 0.3
    """Weight of the previous standard deviation in each refit (0: the elites' alone)."""
    cost: FallCostConfig = FallCostConfig(tumble_penalty=1.0, head_weight=0.01)
    """A candidate's cost beyond its falls' mean max impulse (its tumbles, head peaks, head contact and pitch)."""
    duration_s: float = 1.5
    """Length of each fall from the push's start (s), as eval.py --full-body's."""
    physics: PhysicsConfig = PhysicsConfig()
    """The simulator of the search's falls (MJX's backend, time step, solver iterations; docs/body.md, "Physics")."""
    random: RandomFallsConfig = RandomFallsConfig()
    """The randomised falls (as eval.py --full-body --random-falls draws them)."""
    seed: int = 0
    """Seed of the falls and of the sampling."""
    run: RunFields = RunConfig()
    """Where the run writes (``--out-dir``, ``--run-name``: default reflex-<timestamp>), ``--resume`` (beside it only
    --iterations, to search on, and --[no-]progress), ``--[no-]progress``."""
    chunk: int = 0
    """Falls per MJX call (0: every candidate's falls in one batch, as on a GPU). The last chunk is padded to the same
    size, so one compiled rollout serves them all. Smaller calls bound a CPU's memory; fallmace reflex starts JAX so that
    no call size deadlocks jaxlib's batched Cholesky (docs/rl.md, "The CPU deadlock")."""

    def __post_init__(self):
        n = type(self).__name__
        for field, lo in (("keyframes", 1), ("iterations", 1), ("population", 2), ("elites", 1), ("falls", 1),
                          ("eval_falls", 1), ("eval_every", 1)):
            _check(n, field, getattr(self, field), lo, 1e7)
        _check(n, "elites", self.elites, 1, self.population - 1)
        if self.fixed_falls and self.falls != self.eval_falls:
            raise ValueError(f"{n}.falls must equal eval_falls ({self.eval_falls}) with fixed_falls; got {self.falls}")
        _check(n, "init_pose_std", self.init_pose_std, 0.0, 3.0, lo_open=True)
        _check(n, "init_delay_std", self.init_delay_std, 0.0, 1.0, lo_open=True)
        _check(n, "init_pitch_std", self.init_pitch_std, 0.0, 1.5, lo_open=True)
        names = self.trigger.split(",") if isinstance(self.trigger, str) else ()
        if not names or any(t.strip() not in TRIGGERS for t in names):
            raise ValueError(f"{n}.trigger must be one of {TRIGGERS}, or one per stance, comma-separated; got "
                             f"{self.trigger!r}")
        for d in self.init_delays:
            _check(n, "init_delays", d, 0.0, 1.0)
        for d in self.init_pitch:
            _check(n, "init_pitch", d, 0.0, 3.2)
        if not self.init_delays or not self.init_pitch:
            raise ValueError(f"{n}.init_delays and init_pitch must name at least one value each")
        _check(n, "min_std", self.min_std, 0.0, 1.0)
        _check(n, "smoothing", self.smoothing, 0.0, 1.0, hi_open=True)
        _check(n, "duration_s", self.duration_s, self.random.push_s_max + 0.05, 10.0)


    def stance_triggers(self, n_stances: int) -> tuple[str, ...]:
        """(S,) each stance's trigger; refused if ``trigger`` names neither one nor ``n_stances``."""
        return tuple(stance_triggers(self.trigger, n_stances, f"{type(self).__name__}.trigger"))


REFLEX_PRESETS: dict[str, tuple[str, ReflexConfig]] = {
    "gpu": ("the real run on one GPU (default): 64 candidates x 32 falls per stance, 20 iterations", ReflexConfig()),
    "cpu": ("a real run on a CPU's cores: 12 candidates x 4 falls per stance, 12 iterations, 32 falls per MJX call "
            "(about 12 min on 2 cores)",
            ReflexConfig(iterations=12, population=12, elites=3, falls=4, eval_falls=6, chunk=32)),
    "quick": ("a smoke run: 4 candidates x 2 falls per stance, 2 iterations",
              ReflexConfig(iterations=2, population=4, elites=2, falls=2, eval_falls=2)),
}
"""``fallmace reflex``'s ``--preset`` choices: (description, config)."""
