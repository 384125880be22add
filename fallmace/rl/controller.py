"""The exported joint-space policy as a full-body controller (``rollout.Controller``), for eval.py's falls.

It observes (``env.observe``) and sets new joint targets every ``substeps``
physics steps, holding them in between, exactly as the environment it was
trained in; the weights are traced inputs, so each policy of the same shape
reuses the compiled rollout. Its JAX forward pass is the numpy deployment's
(``fallmace.deploy.joint_policy``), checked by the export parity test.

Three guards, off by default (the policy as trained), wrap it as a robot runs
it (docs/rl.md, "Guards"; ``deploy.joint_policy.GuardedJointPolicy`` with
numpy): ``onset_tilt`` holds the start pose until the torso has tilted that far
from its start (a push the robot stands through moves nothing);
``filter_tau`` low-passes the targets (a first-order filter of that time
constant) once the current contact is a landing part, not a foot (the
policy's fast corrections on the floor shake the head), or from its first
query on (``filter_from_onset``: its onset motion shakes the head too);
``hold_after_s`` freezes the policy's targets from that time on (its training
horizon: past it, its observations leave what it was trained on).

A policy trained under a target filter (``EnvConfig.filter_tau``; its export's
``filter_tau_s`` > 0) always runs with that filter from its first query, guards
or not: the filter is part of the policy as trained, and the guard filter's
settings do not apply to it.

``obs_noise`` adds Gaussian noise to the sensed part of every observation the
policy is queried with (``EnvConfig.obs_noise``'s entries and units): the
evaluation's noisy sensors, each fall with its own stream.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.body import falls, rollout
from fallmace.body.scene import Scene
from fallmace.deploy.joint_policy import FILTER_FROM, FILTER_FROM_CHOICES, FILTER_TAU, ONSET_TILT, JointPolicy
from fallmace.infra.export_format import read_export
from fallmace.rl.env import observe, targets, with_sensor_noise


@struct.dataclass
class JointPolicyInputs:
    """The policy's arrays (traced) and its static layout."""

    arrays: dict
    """``obs_mean``, ``obs_std``, ``w{i}``, ``b{i}`` (``ppo.export_arrays``)."""
    feet: tuple[int, ...] = struct.field(pytree_node=False)
    landing_parts: tuple[int, ...] = struct.field(pytree_node=False)
    """Body parts whose contact counts as landed (``training.landing_parts``)."""
    substeps: int = struct.field(pytree_node=False)
    action_scale: float = struct.field(pytree_node=False)
    n_layers: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)
    obs_clip: float = struct.field(pytree_node=False, default=float("inf"))
    """Bound of the normalised observation (inf: unclipped)."""
    onset_tilt: float = 0.0
    """Guard: the start pose is held until the torso's up axis has turned this far from its start (rad; 0: the
    policy acts from the first step)."""
    hold_after_s: float = float("inf")
    """Guard: from this time on (s since the push began) the policy's last targets are held (inf: never)."""
    filter_tau: float = 0.0
    """Guard: the time constant (s) of the low-pass filter on the targets (0: none)."""
    filter_from_onset: bool = False
    """Guard: the filter starts with the policy's first query (True) or once a landing part is the current contact."""
    obs_noise: float = struct.field(pytree_node=False, default=0.0)
    """Standard deviation of the noise on the sensed observation entries (0: none; static, so a noise-free
    evaluation compiles without it)."""


@struct.dataclass
class JointState:
    targets: jax.Array
    """(nu,) the targets being held."""
    k: jax.Array
    """Physics steps so far under this controller."""
    next_k: jax.Array
    """The step of the next query: every ``substeps`` steps from the first step past the onset guard."""
    active: jax.Array
    """The onset guard has passed (the policy has been queried)."""
    sent: jax.Array
    """(nu,) the targets sent to the servos: ``targets``, low-passed once filtering."""
    filtering: jax.Array
    """The filter has started (the onset, or a landing part has been the current contact)."""
    key: jax.Array
    """(2,) uint32: the fall's observation-noise stream, moved on at every physics step."""


def action(inputs: JointPolicyInputs, obs) -> jax.Array:
    """(nu,) the deterministic action in [-1, 1] (``JointPolicy.action`` in JAX)."""
    a = inputs.arrays
    h = jnp.clip((obs - a["obs_mean"]) / a["obs_std"], -inputs.obs_clip, inputs.obs_clip)
    for i in range(inputs.n_layers):
        h = h @ a[f"w{i}"] + a[f"b{i}"]
        if i < inputs.n_layers - 1:
            h = jax.nn.swish(h)
    return jnp.tanh(h[: inputs.action_size])


def tilt_from_start(scene: Scene, sim: rollout.FallSim) -> jax.Array:
    """The angle (rad) between the torso's up axis now and in the start pose ``sim.qpos0``, in any direction."""
    m = scene.mj_model
    adr = int(m.jnt_qposadr[m.body_jntadr[scene.torso_body]])
    w, x, y, z = (sim.qpos0[adr + 3 + i] for i in range(4))
    up0 = jnp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])  # the quaternion's z axis
    up = sim.data.xmat[scene.torso_body][:, 2]
    return jnp.arccos(jnp.clip(up @ up0 / jnp.linalg.norm(up0), -1.0, 1.0))


def joint_policy_control(scene: Scene, sim: rollout.FallSim, cs: JointState, inputs: JointPolicyInputs):
    active = cs.active | (tilt_from_start(scene, sim) >= inputs.onset_tilt)
    query = active & (cs.k >= cs.next_k) & (sim.data.time < inputs.hold_after_s)
    obs, key = observe(scene, np.asarray(inputs.feet), sim), cs.key
    if inputs.obs_noise > 0:
        obs, key = with_sensor_noise(obs, key, inputs.obs_noise, inputs.action_size)
    new = targets(scene, sim, action(inputs, obs), inputs.action_scale)
    t = jnp.where(query, new, cs.targets)
    next_k = jnp.where(query, cs.k + inputs.substeps, jnp.where(active, cs.next_k, cs.k + 1))
    landed = jnp.any(sim.contact == jnp.asarray(inputs.landing_parts, jnp.int32))
    filtering = cs.filtering | landed | (inputs.filter_from_onset & active)
    alpha = 1.0 - jnp.exp(-scene.dt / jnp.maximum(inputs.filter_tau, 1e-9))
    sent = jnp.where(filtering & (inputs.filter_tau > 0), cs.sent + alpha * (t - cs.sent), t)
    return sent, cs.replace(targets=t, k=cs.k + 1, next_k=next_k, active=active, sent=sent, filtering=filtering,
                            key=key)


def load_inputs(path, scene: Scene, guards: bool = False, onset_tilt: float = ONSET_TILT,
                filter_tau: float = FILTER_TAU, filter_from: str = FILTER_FROM,
                obs_noise: float = 0.0) -> JointPolicyInputs:
    """The controller inputs of a ``joint_policy.npz``; refused if exported for another robot or actuator set.
    With ``guards``: the onset guard at ``onset_tilt`` (rad), the target filter of ``filter_tau`` (s) from
    ``filter_from`` ("onset" or "landing") and the hold from the policy's training horizon on (its export's
    ``horizon_s``; never for an export without one). An export trained under a filter (``filter_tau_s`` > 0) has
    that filter from the onset, with or without ``guards``, whatever ``filter_tau`` and ``filter_from`` say.
    ``obs_noise``: the sensors' noise (``JointPolicyInputs.obs_noise``)."""
    if filter_from not in FILTER_FROM_CHOICES:
        raise ValueError(f"filter_from must be one of {FILTER_FROM_CHOICES}; got {filter_from!r}")
    try:
        arrays, meta = read_export(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
        raise ValueError(f"joint-policy export {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
    policy = JointPolicy(arrays, meta)  # validates the format and the shapes
    filter_tau, filter_from = policy.filter_setting(filter_tau, filter_from)
    filtered = guards or policy.filter_tau_s > 0  # a trained filter is part of the policy, guards or not
    m = scene.mj_model
    actuators = [m.actuator(i).name for i in range(m.nu)]
    if meta["robot"] != scene.spec.name or meta["actuators"] != actuators:
        raise ValueError(f"{path} was exported for robot {meta['robot']!r} with actuators {meta['actuators']}, "
                         f"not {scene.spec.name!r} with {actuators}")
    feet = tuple(scene.spec.part_names.index(p) for p in meta["feet"])
    return JointPolicyInputs(arrays={k: jnp.asarray(v) for k, v in arrays.items()}, feet=feet,
                             landing_parts=tuple(policy.landing_parts or ()),
                             substeps=max(1, int(round(policy.control_dt / scene.dt))), action_scale=policy.action_scale,
                             n_layers=meta["n_layers"], action_size=meta["action_size"],
                             obs_clip=policy.obs_clip, onset_tilt=float(onset_tilt) if guards else 0.0,
                             hold_after_s=policy.horizon_s if guards and policy.horizon_s else float("inf"),
                             filter_tau=filter_tau if filtered else 0.0,
                             filter_from_onset=filtered and filter_from == "onset", obs_noise=float(obs_noise))


NOISE_SEED = 2017
"""Seed of the observation-noise streams: fall i of a batch draws from ``fold_in(PRNGKey(NOISE_SEED), i)``."""


def initial_states(sims) -> JointState:
    """(B,) the controller's states at the start of the pushed falls ``sims``: the start pose's targets held, each
    fall's noise stream keyed by its row."""
    b = sims.ctrl0.shape[0]
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(NOISE_SEED), i))(jnp.arange(b))
    return JointState(targets=sims.ctrl0, k=jnp.zeros(b, jnp.int32), next_k=jnp.zeros(b, jnp.int32),
                      active=jnp.zeros(b, bool), sent=sims.ctrl0, filtering=jnp.zeros(b, bool), key=keys)


def joint_policy_falls(scene: Scene, sims, inputs: JointPolicyInputs, **kw):
    """The joint-space policy from the pushed falls ``sims`` on (``falls.continue_falls``): (summaries, traces)."""
    return falls.continue_falls(scene, joint_policy_control, sims, initial_states(sims), inputs=inputs, **kw)
