"""``fallmace deploy-sim``'s configuration (frozen, validated when built; the field docstrings are its --help)."""

from __future__ import annotations

import dataclasses
from typing import Literal

from fallmace.config import _check


@dataclasses.dataclass(frozen=True)
class DeploySimConfig:
    """fallmace deploy-sim: an exported policy run as a robot runs it, in CPU MuJoCo (float64) with numpy alone, on
    pushed falls; beside an MJX evaluation of the same falls, the sim-to-sim table (docs/deploy.md)."""

    robot: str = "bioloidgp"
    """Robot: a folder name under fallmace/robots/ or a path to a robot folder."""
    policy: str = "robot"
    """What runs: 'unplanned' (the start pose held), 'robot' or 'robot:any' (the joint-space policies the robot
    folder ships), a joint_policy.npz or a fallmace ppo run directory, or 'reflex:robot' / 'reflex:FILE_OR_RUN'
    (a fall reflex: the robot folder's reflex.npz, a reflex.npz or a fallmace reflex run directory)."""
    starts: str = "sweep"
    """The falls: 'sweep' (every stance x the sweep's pushes, forward) or a fallmace eval --full-body output
    directory with a randomised set (its random_falls.npz, perturbed robots included; its duration and push phase)."""
    set: Literal["random", "sweep"] = "random"
    """With an evaluation directory as ``starts``: replay its randomised set (random_falls.npz) or its sweep (the
    stances' keyframes pushed forward with its pushes_N)."""
    compare: bool = True
    """With an evaluation directory as ``starts``: the sim-to-sim table against its random_falls.csv or
    full_body_sweep.csv (the MJX figures of the same controller on the same falls)."""
    duration_s: float = 0.0
    """Each fall's length from the push's start (s); 0: the evaluation's (1.5 s for the sweep)."""
    obs_noise: float = 0.0
    """Gaussian noise (std) on the observation's sensed entries, as ``fallmace ppo --env.obs-noise``."""
    delay_s: float = 0.0
    """Extra action delay (s): the servos receive each target this much later (on top of a perturbed fall's own)."""
    backend: Literal["numpy", "onnx"] = "numpy"
    """How the joint policy is evaluated: numpy (``deploy.joint_policy``) or its ONNX graph in onnxruntime on one
    thread (``deploy.onnx_export``, written beside the output; the ``onnx`` extra)."""
    guards: bool = True
    """Run the joint policy with its guards (docs/rl.md, "Guards"), as ``fallmace eval`` does by default."""
    limit: int = 0
    """Run only the first ``limit`` falls (0: all)."""
    video: tuple[int, ...] = ()
    """Falls (indices into the set) to render as videos (MP4 with the ``video`` extra, else GIF) into ``out``."""
    seed: int = 0
    """Seed of the sensor noise."""
    out: str = ""
    """Directory to write (default: deploy_sim_<policy> inside the evaluation directory, runs/deploy-sim-<policy>
    for the sweep)."""

    def __post_init__(self):
        n = type(self).__name__
        _check(n, "duration_s", self.duration_s, 0.0, 30.0)
        _check(n, "obs_noise", self.obs_noise, 0.0, 1.0)
        _check(n, "delay_s", self.delay_s, 0.0, 1.0)
        for field in ("limit", "seed"):
            value = getattr(self, field)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{n}.{field} must be an integer >= 0; got {value!r}")
        if any(i < 0 for i in self.video):
            raise ValueError(f"{n}.video must be fall indices >= 0; got {self.video!r}")
