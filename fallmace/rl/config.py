"""Configuration of the joint-space fall environment and its PPO training (frozen dataclasses, validated when built).

The field docstrings are ``fallmace ppo --help``. There is no paper setting to
default to (the paper names deep RL in joint space as future work); the defaults
are the real run on one GPU, the ``quick`` preset a CPU smoke run.
"""

from __future__ import annotations

import dataclasses
import json
import math

from fallmace.config import (
    ROBUST_DYNAMICS,
    DynamicsConfig,
    FallCostConfig,
    PhysicsConfig,
    RandomFallsConfig,
    RunConfig,
    RunFields,
    _check,
)


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """One progress variable p that rises from 0 to 1 over the first ``ramp_fraction`` of a PPO run (linearly in its
    environment steps; 1 from the start where ``ramp_fraction`` is 0) and widens what the falls ask of the policy.
    Each pool of fresh starts (drawn at every evaluation interval) takes the p of the step it is drawn at, so the
    curriculum's stages are the run's evaluation segments and a resume continues them exactly. Every fraction below
    is where its range starts at p = 0; at p = 1 each is the environment's full range, and the evaluation falls are
    always the full ranges'."""

    ramp_fraction: float = 0.0
    """Fraction of ``num_timesteps`` over which p rises from 0 to 1 (0: no curriculum, p = 1 throughout)."""
    push_start: float = 1.0
    """The pushes' range at p = 0, as a fraction of (push_max - push_min) above push_min: 0.5 draws 1-4.5 N of the
    1-8 N range first."""
    dynamics_start: float = 1.0
    """The perturbed dynamics' width at p = 0, as a fraction of every ``dynamics`` range (each drawn field moved that
    fraction of its way from the MJCF's value; the delay likewise)."""
    cost_start: float = 1.0
    """The costs' weights at p = 0 (tumble, head peak, head contact, pitch, tilt), as a fraction of ``cost``'s."""
    filter_start: float = 1.0
    """The target filter's time constant at p = 0, as a fraction of ``filter_tau`` (0: no filter at first, so the
    early policy explores with unsmoothed targets and learns under the full filter by the ramp's end)."""

    def __post_init__(self):
        n = type(self).__name__
        for field in ("ramp_fraction", "push_start", "dynamics_start", "cost_start", "filter_start"):
            _check(n, field, getattr(self, field), 0.0, 1.0)

    @property
    def active(self) -> bool:
        return self.ramp_fraction > 0 and (self.push_start, self.dynamics_start, self.cost_start,
                                           self.filter_start) != (1.0, 1.0, 1.0, 1.0)

    def progress(self, step: int, num_timesteps: int) -> float:
        """p at environment step ``step`` of a run of ``num_timesteps``."""
        if self.ramp_fraction <= 0:
            return 1.0
        return float(min(1.0, step / (self.ramp_fraction * num_timesteps)))


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The fall environment (``fallmace.rl.env.FallEnv``)."""

    control_hz: float = 50.0
    """Control rate (Hz): new joint targets every 1 / control_hz s, held over the 1 ms physics steps between (the
    servos' own loop). 50 Hz gives the policy a decision per 20 ms impulse window."""
    duration_s: float = 1.5
    """Length of a fall from the push's start (s), as eval.py --full-body's."""
    action_scale: float = 1.0
    """Joint target offset (rad) from the start pose's at an action of +-1."""
    cost: FallCostConfig = FallCostConfig()
    """What the reward charges beyond the impulse, as the rises of each term (they telescope to the fall's totals:
    minus the max impulse, ``tumble_penalty`` once the torso passes upside down, ``head_weight`` x the head peak,
    ``head_contact_weight`` x the head part's largest window, ``pitch_weight`` x the pitch past ``pitch_limit``,
    ``tilt_weight`` x the tilt past ``tilt_limit``)."""
    filter_tau: float = 0.0
    """Time constant (s) of a first-order low-pass filter on the joint targets, from the first control step on (0:
    none): the policy learns with the smoothed servo commands it then always runs with (its export records it;
    docs/rl.md, "The environment"; docs/log/rl.md, "The smooth policy")."""
    settle_speed: float = 0.05
    """The episode ends once every joint moves slower than this after the push (rad/s, m/s): the fall is over."""
    random: RandomFallsConfig = RandomFallsConfig()
    """The starts (``falls.random_starts``); ``random.push_angle_max`` pi: pushes from any horizontal direction."""
    physics: PhysicsConfig = PhysicsConfig()
    """The simulator (MJX's backend, time step, solver iterations; docs/body.md, "Physics")."""
    dynamics: DynamicsConfig = DynamicsConfig()
    """Each episode's robot perturbed (``body.dynamics``: masses, COM, friction, gains, damping, armature, an action
    delay): a policy trained on many robots, not on one MJCF (``config.ROBUST_DYNAMICS``: the robustness ranges)."""
    obs_noise: float = 0.0
    """Standard deviation of Gaussian noise added at every control step to the sensed part of the observation (the
    joint angles, rad; the joint velocities, rad/s x 0.1; gravity's direction; the gyro, rad/s x 0.1; the
    accelerometer, G), in those units: 0.02 is 1.1 degrees on an encoder and 0.2 rad/s on the gyro."""
    curriculum: CurriculumConfig = CurriculumConfig()
    """The stages of a run (``CurriculumConfig``): pushes, perturbed dynamics and costs widened as training goes."""

    def __post_init__(self):
        n = type(self).__name__
        _check(n, "control_hz", self.control_hz, 1.0, 1000.0)
        _check(n, "duration_s", self.duration_s, self.random.push_s_max + 0.05, 10.0)
        _check(n, "action_scale", self.action_scale, 0.0, 3.2, lo_open=True)
        _check(n, "filter_tau", self.filter_tau, 0.0, 10.0)
        _check(n, "settle_speed", self.settle_speed, 0.0, 10.0)
        _check(n, "obs_noise", self.obs_noise, 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """fallmace ppo: a joint-space fall policy learned end to end in MJX with Brax's PPO (docs/rl.md)."""

    robot: str = "bioloidgp"
    """Robot: a folder name under fallmace/robots/ or a path to a robot folder."""
    trainer: str = "jax"
    """PPO implementation: jax (``fallmace.rl.jaxppo``, plain jit/vmap/scan; runs everywhere) or brax (Brax's
    ``ppo.train``; hangs on CPU jaxlib 0.10, docs/rl.md)."""
    seed: int = 0
    """Seed of the starts, the network and the exploration."""
    env: EnvConfig = EnvConfig()
    num_timesteps: int = 30_000_000
    """Environment (control) steps of training."""
    num_envs: int = 4096
    """Falls rolled out in parallel. Brax's auto-reset returns each to its first start: num_envs distinct starts."""
    unroll_length: int = 10
    """Control steps per rollout segment."""
    batch_size: int = 512
    """Segments per minibatch."""
    num_minibatches: int = 32
    """Minibatches per update epoch (batch_size x num_minibatches must be a multiple of num_envs)."""
    num_updates_per_batch: int = 4
    """Epochs over each batch."""
    learning_rate: float = 3e-4
    """Adam step size."""
    entropy_cost: float = 1e-3
    """Entropy bonus weight."""
    clipping_epsilon: float = 0.3
    """PPO's ratio clip (Brax's default)."""
    gae_lambda: float = 0.95
    """Generalised advantage estimation's lambda."""
    max_grad_norm: float = 1.0
    """Global gradient-norm clip (jax trainer)."""
    discounting: float = 0.995
    """Discount per control step (close to 1: the return is the fall's max impulse)."""
    reward_scaling: float = 10.0
    """Reward multiplier inside PPO (a fall's impulse is about 1 N s)."""
    policy_hidden: tuple[int, ...] = (128, 128, 128)
    """Hidden layer sizes of the policy MLP."""
    value_hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer sizes of the value MLP."""
    policy_init_scale: float = 0.01
    """Factor on the policy's output layer at initialisation (jax trainer; CleanRL's and PureJaxRL's 0.01): the
    initial deterministic policy then holds the start pose, Unplanned, and its exploration std is softplus(0),
    0.69 in pre-tanh units, on every joint. 1: the layer as initialised (lecun-uniform), a policy that flails."""
    num_evals: int = 20
    """Evaluations (and checkpoints) over the run, on num_eval_envs fresh falls."""
    num_eval_envs: int = 256
    """Falls of each evaluation."""
    init_from: str = ""
    """A PPO run directory (jax trainer, same network sizes) whose checkpoint's policy, value and observation
    normaliser start this run, with a fresh optimiser at step 0: fine-tuning a trained policy in a changed
    environment (e.g. a longer horizon or a target filter). Or a joint-policy export (.npz, e.g. the robot
    folder's joint_policy.npz) of the same sizes, action scale and control rate: its policy and normaliser, with a
    fresh value function (set value_warmup_steps). Empty: fresh parameters."""
    value_warmup_steps: int = 0
    """Environment steps at the start of a run in which only the value function learns (the policy and the
    observation normaliser are held), after which the optimiser starts afresh: a fresh critic's first, poor
    advantages do not move a trained policy (use with init_from an export). 0: none."""
    run: RunFields = RunConfig()
    """Where the run writes (``--out-dir``, ``--run-name``: default ppo-<timestamp>), ``--resume`` (beside it only
    --cache-dir and --[no-]progress: the evaluation grid is the run's), ``--[no-]progress`` (a bar, one step per
    evaluation)."""

    def __post_init__(self):
        n = type(self).__name__
        for field, lo in (("seed", 0), ("num_timesteps", 1), ("num_envs", 1), ("unroll_length", 1), ("batch_size", 1),
                          ("num_minibatches", 1), ("num_updates_per_batch", 1), ("num_evals", 1), ("num_eval_envs", 1),
                          ("value_warmup_steps", 0)):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= 2**40:
                raise ValueError(f"{n}.{field} must be an integer in [{lo}, {2**40}]; got {value!r}")
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(f"{n}.batch_size x num_minibatches ({self.batch_size} x {self.num_minibatches}) must be a "
                             f"multiple of num_envs ({self.num_envs})")
        _check(n, "learning_rate", self.learning_rate, 0.0, 1.0, lo_open=True)
        if self.trainer not in ("jax", "brax"):
            raise ValueError(f"{n}.trainer must be 'jax' or 'brax'; got {self.trainer!r}")
        if self.init_from and self.trainer != "jax":
            raise ValueError(f"{n}.init_from needs trainer 'jax'; got trainer {self.trainer!r}")
        if self.value_warmup_steps and self.trainer != "jax":
            raise ValueError(f"{n}.value_warmup_steps needs trainer 'jax'; got trainer {self.trainer!r}")
        _check(n, "entropy_cost", self.entropy_cost, 0.0, 1.0)
        _check(n, "clipping_epsilon", self.clipping_epsilon, 0.0, 1.0, lo_open=True)
        _check(n, "gae_lambda", self.gae_lambda, 0.0, 1.0)
        _check(n, "max_grad_norm", self.max_grad_norm, 0.0, 1e6, lo_open=True)
        _check(n, "discounting", self.discounting, 0.0, 1.0, lo_open=True)
        _check(n, "reward_scaling", self.reward_scaling, 0.0, 1e6, lo_open=True)
        _check(n, "policy_init_scale", self.policy_init_scale, 0.0, 10.0, lo_open=True)
        for field in ("policy_hidden", "value_hidden"):
            sizes = getattr(self, field)
            if not sizes or any(not isinstance(s, int) or not 1 <= s <= 4096 for s in sizes):
                raise ValueError(f"{n}.{field} must be layer sizes in [1, 4096]; got {sizes!r}")

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self), default=str))


SAFE_FALL_ENV = EnvConfig(
    duration_s=4.0, filter_tau=0.15,
    cost=FallCostConfig(tumble_penalty=3.0, head_weight=0.06, head_contact_weight=2.0, head_touch_penalty=1.0,
                        tilt_limit=1.92, tilt_weight=2.0),
    random=RandomFallsConfig(push_angle_max=math.pi), dynamics=ROBUST_DYNAMICS, obs_noise=0.02,
    curriculum=CurriculumConfig(ramp_fraction=0.3, push_start=0.5, dynamics_start=0.0))
"""The safe-fall recipe's environment (docs/rl.md, "The safe-fall recipe"): pushes from every horizontal direction,
a 4 s horizon, the servo targets low-passed (0.15 s), the costs of the shipped forward policy with the pitch cost
turned into a tilt cost about any axis and 1 N s for any touch of the head part (the head and chest), every fall on
a perturbed robot (``config.ROBUST_DYNAMICS``) with noisy sensors, and a curriculum that starts with half the push
range on the MJCF's robot and widens both to the full ranges over the first 30% of the run. 30 M steps: about 7
minutes on one H100 or H200 (docs/rl.md, "The safe-fall recipe")."""

PPO_PRESETS: dict[str, tuple[str, PPOConfig]] = {
    "gpu": ("the real run on one GPU (default)", PPOConfig()),
    "safe-fall": ("the every-direction safe-fall recipe for any robot folder (--robot), from scratch on one GPU: "
                  "perturbed robots, noisy sensors, a curriculum (SAFE_FALL_ENV)",
                  PPOConfig(env=SAFE_FALL_ENV, num_timesteps=30_000_000, num_evals=20)),
    "cpu": ("a real run on a CPU's cores: 64 falls at a time, 600,000 steps (hours on 2 cores; the GPU run's env)",
            PPOConfig(num_timesteps=600_000, num_envs=64, unroll_length=10, batch_size=64, num_minibatches=4,
                      learning_rate=1e-3, num_evals=30, num_eval_envs=64)),
    "quick": ("a CPU smoke run: 64 falls of 0.6 s at 25 Hz, 8192 steps",
              PPOConfig(env=EnvConfig(control_hz=25.0, duration_s=0.6), num_timesteps=8192, num_envs=64, unroll_length=8,
                        batch_size=32, num_minibatches=4, num_updates_per_batch=4, learning_rate=1e-3,
                        policy_hidden=(32, 32), value_hidden=(64, 64), num_evals=2, num_eval_envs=64)),
}
"""fallmace ppo's ``--preset`` choices: (description, config)."""

