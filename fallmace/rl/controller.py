"""The exported joint-space policy as a full-body controller (``rollout.Controller``), for eval.py's falls.

It observes (``env.observe``) and sets new joint targets every ``substeps``
physics steps, holding them in between, exactly as the environment it was
trained in; the weights are traced inputs, so each policy of the same shape
reuses the compiled rollout. Its JAX forward pass is the numpy deployment's
(``fallmace.deploy.joint_policy``), checked by the export parity test.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.body import falls, rollout
from fallmace.body.scene import Scene
from fallmace.deploy.joint_policy import JointPolicy
from fallmace.infra.export_format import read_export
from fallmace.rl.env import observe, targets


@struct.dataclass
class JointPolicyInputs:
    """The policy's arrays (traced) and its static layout."""

    arrays: dict
    """``obs_mean``, ``obs_std``, ``w{i}``, ``b{i}`` (``ppo.export_arrays``)."""
    feet: tuple[int, ...] = struct.field(pytree_node=False)
    substeps: int = struct.field(pytree_node=False)
    action_scale: float = struct.field(pytree_node=False)
    n_layers: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)
    obs_clip: float = struct.field(pytree_node=False, default=float("inf"))
    """Bound of the normalised observation (inf: unclipped)."""


@struct.dataclass
class JointState:
    targets: jax.Array
    """(nu,) the targets being held."""
    k: jax.Array
    """Physics steps so far under this controller."""


def action(inputs: JointPolicyInputs, obs) -> jax.Array:
    """(nu,) the deterministic action in [-1, 1] (``JointPolicy.action`` in JAX)."""
    a = inputs.arrays
    h = jnp.clip((obs - a["obs_mean"]) / a["obs_std"], -inputs.obs_clip, inputs.obs_clip)
    for i in range(inputs.n_layers):
        h = h @ a[f"w{i}"] + a[f"b{i}"]
        if i < inputs.n_layers - 1:
            h = jax.nn.swish(h)
    return jnp.tanh(h[: inputs.action_size])


def joint_policy_control(scene: Scene, sim: rollout.FallSim, cs: JointState, inputs: JointPolicyInputs):
    new = targets(scene, sim, action(inputs, observe(scene, np.asarray(inputs.feet), sim)), inputs.action_scale)
    t = jnp.where(cs.k % inputs.substeps == 0, new, cs.targets)
    return t, cs.replace(targets=t, k=cs.k + 1)


def load_inputs(path, scene: Scene) -> JointPolicyInputs:
    """The controller inputs of a ``joint_policy.npz``; refused if exported for another robot or actuator set."""
    try:
        arrays, meta = read_export(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
        raise ValueError(f"joint-policy export {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
    policy = JointPolicy(arrays, meta)  # validates the format and the shapes
    m = scene.mj_model
    actuators = [m.actuator(i).name for i in range(m.nu)]
    if meta["robot"] != scene.spec.name or meta["actuators"] != actuators:
        raise ValueError(f"{path} was exported for robot {meta['robot']!r} with actuators {meta['actuators']}, "
                         f"not {scene.spec.name!r} with {actuators}")
    feet = tuple(scene.spec.part_names.index(p) for p in meta["feet"])
    return JointPolicyInputs(arrays={k: jnp.asarray(v) for k, v in arrays.items()}, feet=feet,
                             substeps=max(1, int(round(policy.control_dt / scene.dt))), action_scale=policy.action_scale,
                             n_layers=meta["n_layers"], action_size=meta["action_size"],
                             obs_clip=policy.obs_clip)


def joint_policy_falls(scene: Scene, sims, inputs: JointPolicyInputs, **kw):
    """The joint-space policy from the pushed falls ``sims`` on (``falls.continue_falls``): (summaries, traces)."""
    cs = JointState(targets=sims.ctrl0, k=jnp.zeros(sims.ctrl0.shape[0], jnp.int32))
    return falls.continue_falls(scene, joint_policy_control, sims, cs, inputs=inputs, **kw)
