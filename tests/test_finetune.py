"""Full-body fine-tuning: the measured transitions by hand, the randomised starts, and a tiny run that must lower the
measured impulse of a fixed set of falls."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.body import events, finetune
from fallmace.config import FINETUNE_LEARNER
from fallmace.model.abstract import FallState


def _states(values):
    v = jnp.asarray(values, jnp.float32)[None]
    return FallState(c1=jnp.zeros_like(v, jnp.int32), theta1=v, dtheta1=v, r1=v, dr1=v, t=v)


def test_measured_transitions_by_hand():
    """Two planned contacts (hands, then head) and three measured ones (hands 0.3, head 0.5, r_heel 0.8 N s): the
    first transition takes the hands' impulse and goes on to the state at the head's touch; the last planned one takes
    the largest of its own and every later contact's; a tumble makes it count at least the tumble impulse."""
    e = events.MAX_EVENTS
    pad = lambda xs, fill: jnp.asarray([list(xs) + [fill] * (e - len(xs))])  # noqa: E731
    log = events.log_init()
    log = jax.tree.map(lambda x: x[None], log).replace(
        n=jnp.asarray([3]), part=pad([6, 7, 1], -1), impulse=pad([0.3, 0.5, 0.8], 0.0),
        at_touch=_states([10.0, 11.0, 12.0, 0, 0, 0]))
    pred = jax.tree.map(lambda x: x[None], events.prediction_init()).replace(
        part=pad([6, 7], -1), before=_states([1.0, 2.0, 0, 0, 0, 0]), action=jnp.ones((1, e, 3)))
    tr = finetune.measured_transitions(log, pred)
    assert tr.reward.shape == (e, 1)  # time-major
    np.testing.assert_array_equal(np.asarray(tr.valid[:, 0]), [True, True, False, False, False, False])
    np.testing.assert_allclose(np.asarray(tr.reward[:2, 0]), [1 / 1.3, 1 / 1.8], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(tr.done[:2, 0]), [False, True])
    np.testing.assert_array_equal(np.asarray(tr.part[:2, 0]), [6, 7])
    np.testing.assert_array_equal(np.asarray(tr.s.theta1[:2, 0]), [1.0, 2.0])
    np.testing.assert_array_equal(np.asarray(tr.next.theta1[:2, 0]), [10.0, 11.0])
    tumbled = finetune.measured_transitions(log, pred, jnp.asarray([True]), 2.1)
    np.testing.assert_allclose(np.asarray(tumbled.reward[:2, 0]), [1 / 1.3, 1 / 3.1], rtol=1e-6)
    # A planned contact that never came (the fall stopped first): reward 1, done, its own state as the next.
    short = finetune.measured_transitions(log.replace(n=jnp.asarray([1])), pred)
    np.testing.assert_allclose(np.asarray(short.reward[:2, 0]), [1 / 1.3, 1.0], rtol=1e-6)
    assert bool(short.done[1, 0]) and float(short.next.theta1[1, 0]) == 2.0


def test_random_starts_are_seeded_jittered_and_seated(spec):
    from fallmace.body import falls
    from fallmace.body.scene import make_scene
    from fallmace.config import RandomFallsConfig

    scene = make_scene(spec)
    cfg = RandomFallsConfig()
    a = falls.random_starts(scene, jax.random.PRNGKey(3), 64, cfg)
    b = falls.random_starts(scene, jax.random.PRNGKey(3), 64, cfg)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert set(np.asarray(a.stance)) == {0, 1, 2}
    assert cfg.push_min <= float(a.push.min()) and float(a.push.max()) <= cfg.push_max
    assert cfg.push_s_min <= float(a.push_s.min()) and float(a.push_s.max()) <= cfg.push_s_max
    dq = np.asarray(a.qpos)[:, 7:] - np.asarray(scene.stance_qpos)[np.asarray(a.stance)][:, 7:]
    assert 0.5 * cfg.joint_sigma < dq.std() < 1.5 * cfg.joint_sigma
    # Re-seated: the pivot's sites at the keyframe's height, to the float precision.
    import mujoco

    d = mujoco.MjData(scene.mj_model)
    for i in range(8):
        st = int(a.stance[i])
        sites = scene.part_sites[spec.stances[st].contact]
        heights = []
        for q in (np.asarray(a.qpos[i], float), scene.stance_qpos[st]):
            d.qpos[:] = q
            mujoco.mj_kinematics(scene.mj_model, d)
            heights.append(d.site_xpos[sites, 2].min())
        assert heights[0] == pytest.approx(heights[1], abs=1e-5)


FIXED_LEARNER = dataclasses.replace(FINETUNE_LEARNER, iterations=4, rollouts=4, learning_rate=1e-3, temperature_start=0.2,
                                    temperature_floor=0.2, action_noise=0.2, critic_updates=100, actor_updates=100,
                                    eval_every=4, checkpoint_every=2)
FIXED = {"learner": FIXED_LEARNER, "eval_falls": 4, "fixed_falls": True, "duration_s": 0.5}
"""The tiny CPU setting: 4 fixed falls (pushes 3-6 N), explored afresh for 4 iterations; one evaluation, at the end, so
the policy kept is either the last iterate or the one it started from (no selection among many)."""
MARGIN = 0.08
"""The fine-tuned policy's mean max impulse on the fixed falls must be at least 8% below its start's (measured on
the 2-core CPU: 0.9415 -> 0.7817 N s, -17%; -26% after 6 iterations)."""


def test_finetuning_lowers_the_measured_impulse_of_a_fixed_set_of_falls(tiny_run, tmp_path):
    """Algorithm 1 over MJX falls, on a tiny CPU setting, from the tiny abstract-only run: the greedy policy's mean max
    impulse on the fixed falls drops by ``MARGIN``; the outputs are a run directory that ``fallmace eval`` reads (its
    resume and refusals: tests/test_lifecycle.py)."""
    import json

    from fallmace.apps import finetune as app
    from fallmace.config import FinetuneConfig, RandomFallsConfig
    from fallmace.experiment import load_run

    run_dir, _ = tiny_run
    out = tmp_path / "ft"
    cfg = FinetuneConfig(run_dir=run_dir, out=str(out), progress=False, random=RandomFallsConfig(push_min=3.0, push_max=6.0),
                         **FIXED)
    summary = app.main(cfg)
    start, best = summary["start_validation_max_impulse"], summary["best_validation_max_impulse"]
    assert summary["best_iteration"] == FIXED_LEARNER.iterations, summary
    assert best <= (1 - MARGIN) * start, f"{start:.4f} -> {best:.4f}: {summary}"
    assert summary["best_validation_tumbles"] <= summary["start_validation_tumbles"]
    rows = [json.loads(line) for line in (out / "finetune_metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == list(range(FIXED_LEARNER.iterations + 1))
    tuned = load_run(out)  # config.json + policy.npz: a run directory of its own
    original = load_run(run_dir)
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(tuned.params), jax.tree.leaves(original.params)))
    with pytest.raises(SystemExit, match="already holds"):
        app.main(cfg)
    again = app.main(dataclasses.replace(cfg, resume=True))  # a finished run: nothing to do, the same outcome
    assert again["best_validation_max_impulse"] == pytest.approx(best)
    assert again["start_validation_max_impulse"] == pytest.approx(start)
    print(f"fine-tuning, tiny CPU setting: {start:.4f} -> {best:.4f} N s ({100 * (best / start - 1):+.1f}%)")
