"""Initial states of falls: the distribution N0, single stance states, and a domain check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.config import StartConfig
from fallmace.infra.state_domain import check_fields
from fallmace.model.abstract import FallState
from fallmace.model.robot import RobotSpec


@struct.dataclass
class StartDistribution:
    """N0: a stance drawn uniformly, then Gaussian spread about its pivot state (docs/model.md, N0)."""

    contact: jax.Array
    """(S,) int32 pivot body part of each stance."""
    theta1: jax.Array
    """(S,) rod angle of each stance's keyframe (rad)."""
    r1: jax.Array
    """(S,) rod length of each stance's keyframe (m)."""
    dtheta1_lo: jax.Array
    """(S,) lower clip of the initial angular velocity (rad/s)."""
    dtheta1_hi: jax.Array
    """(S,) upper clip of the initial angular velocity (rad/s)."""
    theta1_std: jax.Array
    r1_std: jax.Array
    dtheta1_mean: jax.Array
    dtheta1_std: jax.Array


def make_start_distribution(spec: RobotSpec, config: StartConfig = StartConfig()) -> StartDistribution:
    f = jnp.float32
    col = lambda attr: jnp.asarray([getattr(s, attr) for s in spec.stances], f)  # noqa: E731
    return StartDistribution(
        contact=jnp.asarray([s.contact for s in spec.stances], jnp.int32), theta1=col("theta1"), r1=col("r1"),
        dtheta1_lo=jnp.asarray([s.dtheta1_range[0] for s in spec.stances], f),
        dtheta1_hi=jnp.asarray([s.dtheta1_range[1] for s in spec.stances], f),
        theta1_std=f(config.theta1_std), r1_std=f(config.r1_std),
        dtheta1_mean=f(config.dtheta1_mean), dtheta1_std=f(config.dtheta1_std),
    )


def sample_initial_states(dist: StartDistribution, key: jax.Array, shape=()) -> tuple[FallState, jax.Array]:
    """Draw states from N0. Returns (FallState of ``shape``, stance index of ``shape``)."""
    k_stance, k_theta, k_r, k_w = jax.random.split(key, 4)
    stance = jax.random.randint(k_stance, shape, 0, dist.contact.shape[0])
    theta1 = dist.theta1[stance] + dist.theta1_std * jax.random.normal(k_theta, shape)
    r1 = dist.r1[stance] + dist.r1_std * jax.random.normal(k_r, shape)
    w = dist.dtheta1_mean + dist.dtheta1_std * jax.random.normal(k_w, shape)
    dtheta1 = jnp.clip(w, dist.dtheta1_lo[stance], dist.dtheta1_hi[stance])
    zero = jnp.zeros(shape, jnp.float32)
    return FallState(c1=dist.contact[stance], theta1=theta1, dtheta1=dtheta1, r1=r1, dr1=zero, t=zero), stance



def one_stance(dist: StartDistribution, stance: int) -> StartDistribution:
    """N0 restricted to stance index ``stance``: its Gaussian spread about that stance's pivot state alone."""
    pick = lambda x: x[stance : stance + 1]  # noqa: E731
    return dist.replace(contact=pick(dist.contact), theta1=pick(dist.theta1), r1=pick(dist.r1),
                        dtheta1_lo=pick(dist.dtheta1_lo), dtheta1_hi=pick(dist.dtheta1_hi))


def fixed_states(dist: StartDistribution, seed: int, n: int) -> FallState:
    """``n`` states of N0 drawn with ``seed``, as numpy arrays: the fixed sets (``fallmace.paper`` seeds)."""
    states, _ = sample_initial_states(dist, jax.random.key(seed), (n,))
    return jax.tree.map(np.asarray, states)


def stance_state(spec: RobotSpec, stance: str, dtheta1: float) -> FallState:
    """The pivot state of a stance's keyframe with a given initial angular velocity (rad/s)."""
    s = spec.stances[spec.stance_index(stance)]
    f = jnp.float32
    return FallState(c1=jnp.int32(s.contact), theta1=f(s.theta1), dtheta1=f(dtheta1), r1=f(s.r1), dr1=f(0.0), t=f(0.0))


def robot_cases(spec: RobotSpec) -> tuple[tuple[str, float], ...]:
    """The 2017 cases for this robot: (stance, push N) with the paper's pushes times the robot's ``push_scale``."""
    from fallmace import paper

    return tuple((stance, float(force * spec.push_scale)) for stance, force in paper.CASES)


def sweep_pushes(spec: RobotSpec, pushes: tuple[float, ...] = ()) -> tuple[float, ...]:
    """The full-body sweep's pushes (N): ``pushes`` where given, else ``paper.SWEEP_PUSHES`` times ``push_scale``."""
    from fallmace import paper

    return tuple(pushes) if pushes else tuple(float(f * spec.push_scale) for f in paper.SWEEP_PUSHES)


def push_to_dtheta1(spec: RobotSpec, stance: str, force: float, duration: float = 0.1) -> float:
    """The push estimate of docs/model.md: dtheta1 = F duration h / (m r1^2 + I), with h the push height.

    The push acts at the head, ``h`` is its height above the pivot in the stance
    (m). A stand-in until the full-body projection measures the real mapping.
    """
    s = spec.stances[spec.stance_index(stance)]
    head_up = spec.zero_pose_points[spec.part_index("head"), 1]
    com_up = s.r1 * np.cos(s.theta1)
    h = com_up + head_up
    return float(force * duration * h / (spec.mass * s.r1**2 + spec.inertia))


def check_state(state: FallState, n_parts: int) -> None:
    """Refuse, with an ``InputError`` naming the field, a concrete state outside the model's domain
    (``fallmace.infra.state_domain``)."""
    check_fields({name: np.asarray(getattr(state, name)) for name in ("c1", "theta1", "dtheta1", "r1", "dr1", "t")}, n_parts,
                 "FallState.")
