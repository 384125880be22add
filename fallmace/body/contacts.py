"""Floor contact forces per body part and the impulse metric of the 2015 code (docs/body.md).

Per step, the whole body's impulse is ``max(0, (sum of vertical contact forces - m g) dt)``,
summed over a sliding 20 ms window; a fall's figure is the largest window over
time. Each step's impulse is shared among the body parts in proportion to their
vertical contact force, so that the parts' windows add up to the body's and the
contact sequence can be printed with each contact's impulse.

On MJX's JAX backend the contacts are read from its contact table: every
contact slot's ``efc_address`` and, with the pyramidal cone and condim 3 of this
scene, four pyramid rows whose forces sum to the normal force. On the Warp
backend, whose contact arrays are shared by all worlds of a batch, they are read
from the floor contact sensors (``physics.prepare_model``): each contact's force
in its frame (the normal force first) and its normal, the same two numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from fallmace.body.scene import Scene
from fallmace.sim.metrics import WINDOW_S, step_impulses, window_steps, window_sums, windowed_impulse  # noqa: F401  (numpy refs)


def part_forces(scene: Scene, d: mjx.Data) -> jax.Array:
    """(P + 1,) vertical floor force on each body part (N); the last entry is geoms of no part."""
    if scene.impl == "warp":
        return part_forces_sensed(scene, d.sensordata)
    c = d._impl.contact
    rows = c.efc_address[:, None] + jnp.arange(4)
    normal = jnp.where(c.efc_address >= 0, d._impl.efc_force[jnp.maximum(rows, 0)].sum(-1), 0.0)
    vertical = normal * jnp.abs(c.frame[:, 0, 2])
    geom_part = jnp.asarray(scene.geom_part)
    part = jnp.maximum(geom_part[c.geom[:, 0]], geom_part[c.geom[:, 1]])  # the non-floor geom's part (the floor is -1)
    return jax.ops.segment_sum(vertical, part, num_segments=scene.n_parts + 1)


def part_forces_sensed(scene: Scene, sensordata) -> jax.Array:
    """(P + 1,) the same from the floor contact sensors' values in ``sensordata`` (nsensordata,)."""
    adr = jnp.asarray(scene.floor_sensors.adr)
    slots = sensordata[jnp.maximum(adr, 0)[..., None] + jnp.arange(6)]  # (G, K, 6): force (3), normal (3)
    vertical = jnp.where(adr >= 0, slots[..., 0] * jnp.abs(slots[..., 5]), 0.0).sum(-1)
    return jax.ops.segment_sum(vertical, jnp.asarray(scene.floor_sensors.part), num_segments=scene.n_parts + 1)


def part_forces_cpu(scene: Scene, d: mujoco.MjData) -> np.ndarray:
    """The same for CPU MuJoCo (``mj_contactForce``)."""
    out = np.zeros(scene.n_parts + 1)
    f = np.zeros(6)
    for i in range(d.ncon):
        con = d.contact[i]
        if con.efc_address < 0:
            continue
        mujoco.mj_contactForce(scene.mj_model, d, i, f)
        part = max(scene.geom_part[con.geom1], scene.geom_part[con.geom2])
        out[part] += f[0] * abs(con.frame[2])
    return out


@struct.dataclass
class ImpulseMeter:
    """Running state of the impulse metric."""

    ring: jax.Array
    """(W,) the last W steps' whole-body impulses (N s)."""
    ring_part: jax.Array
    """(W, P + 1) the same, shared among the parts."""
    k: jax.Array
    """Steps so far."""
    max_window: jax.Array
    """Largest 20 ms window so far (N s): the full body's max impulse."""
    max_part_window: jax.Array
    """(P + 1,) largest window per part (N s)."""


def meter_init(n_parts: int, dt: float) -> ImpulseMeter:
    w = window_steps(dt)
    return ImpulseMeter(ring=jnp.zeros(w), ring_part=jnp.zeros((w, n_parts + 1)), k=jnp.int32(0),
                        max_window=jnp.float32(0.0), max_part_window=jnp.zeros(n_parts + 1))


def meter_update(meter: ImpulseMeter, forces, mass: float, gravity: float, dt: float, active=True) -> ImpulseMeter:
    """Add one step with part forces ``forces`` (P + 1,) N; ``active`` False records nothing (e.g. during the push)."""
    total = forces.sum()
    j = jnp.where(active, jnp.maximum(0.0, (total - mass * gravity) * dt), 0.0)
    share = jnp.where(total > 0, forces / jnp.where(total > 0, total, 1.0), 0.0)
    slot = meter.k % meter.ring.shape[0]
    ring, ring_part = meter.ring.at[slot].set(j), meter.ring_part.at[slot].set(j * share)
    return ImpulseMeter(ring=ring, ring_part=ring_part, k=meter.k + 1, max_window=jnp.maximum(meter.max_window, ring.sum()),
                        max_part_window=jnp.maximum(meter.max_part_window, ring_part.sum(0)))
