"""Weights are traced inputs of the full-body rollout: a second policy of the same shape (another seed, another
checkpoint) reuses the compiled MJX rollout instead of recompiling it with its weights baked in."""

import jax
import numpy as np
import pytest

from fallmace.body import falls, ik
from fallmace.body.scene import make_scene
from fallmace.learning import mace


@pytest.mark.slow
def test_two_policies_compile_the_policy_rollout_once(spec, model):
    scene = make_scene(spec)
    kin = ik.make_kinematics(scene)
    net = mace.make_mace(model, spec.n_experts)
    seed_a, seed_b = net.init(jax.random.key(1)), net.init(jax.random.key(2))
    stance = np.asarray([spec.stance_index("one_foot"), spec.stance_index("two_feet")], np.int32)
    sims, _ = falls.push_phase(scene, jax.numpy.asarray(stance), jax.numpy.asarray([6.0, 8.0], np.float32))
    before = falls._continue._cache_size()
    a, _ = falls.policy_falls(scene, kin, net, model, seed_a, sims, duration_s=0.3)
    after_first = falls._continue._cache_size()
    b, _ = falls.policy_falls(scene, kin, net, model, seed_b, sims, duration_s=0.3)
    assert after_first == before + 1, "the first policy compiles the rollout"
    assert falls._continue._cache_size() == after_first, "the second policy of the same shape must not recompile"
    assert np.all(np.isfinite(a.max_window_impulse)) and np.all(np.isfinite(b.max_window_impulse))
    # The weights really are inputs: the two policies drive the robot differently.
    assert not np.allclose(np.asarray(a.part_window_impulse), np.asarray(b.part_window_impulse)) or \
        not np.allclose(np.asarray(a.first_touch), np.asarray(b.first_touch))
