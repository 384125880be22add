"""Run by ``test_scale.py`` in a process with two forced host devices: each workload on a 1-device mesh and on the
2-device mesh, printed as one JSON line of differences. Not a test module itself (JAX's device count is fixed when
JAX starts, so this needs its own process)."""

from __future__ import annotations

import json
import pathlib
import sys
import tempfile
import time

import numpy as np


def max_diff(a, b) -> float:
    import jax

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)), initial=0.0)) for x, y in zip(la, lb))


def main(cache_dir: str) -> dict:
    import dataclasses

    import jax
    import jax.numpy as jnp

    from fallmace.body import falls
    from fallmace.config import PRESETS, DPConfig, LearnerConfig, RunConfig
    from fallmace.experiment import build_experiment
    from fallmace.infra import sharding
    from fallmace.infra.runtime import prepare_mjx_process
    from fallmace.learning import learner
    from fallmace.model.initial import sample_initial_states
    from fallmace.planning.planner import experience, load_planner

    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    out = {"devices": jax.device_count(), "seconds": {}}
    clock = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        out["seconds"][name] = round(now - clock[0], 1)
        clock[0] = now

    one, two = sharding.make_mesh(jax.devices()[:1]), sharding.make_mesh()
    # The quick preset's experiment (its kinematic tables) with a tiny DP grid: chunks of 3, padded to 4 on two devices.
    cfg = DPConfig(n_theta1=8, n_dtheta1=7, n_r1=3, n_rdot=3, n_theta2=5, batch=3)
    exp = build_experiment(dataclasses.replace(PRESETS["quick"][1], dp=cfg, run=RunConfig(cache_dir=cache_dir)), mesh=two)
    spec, model = exp.spec, exp.model
    lap("experiment")

    # DP: value tables (grid sweeps) and plans of 5 states (chunks of 3 and 2, the 3 padded to 4 on two devices)
    # and a batch of 3. A two-level graph (one-foot pivot -> left heel -> left toe): one value table, few shapes to
    # compile; load_planner on each mesh, each into an empty cache.
    succ = np.zeros((len(spec.parts),) * 2, bool)
    succ[spec.part_index("r_toe"), spec.part_index("l_heel")] = succ[spec.part_index("l_heel"), spec.part_index("l_toe")] = True
    two_level = model.replace(successors=jnp.asarray(succ))
    with tempfile.TemporaryDirectory() as t1, tempfile.TemporaryDirectory() as t2:
        p1 = load_planner(two_level, exp.tables, cfg, t1, mesh=one)
        p2 = load_planner(two_level, exp.tables, cfg, t2, mesh=two)
    assert not p1.from_cache and not p2.from_cache
    out["dp_tables"] = max_diff(p1.tables.values, p2.tables.values)
    out["dp_table_cells"] = int(np.count_nonzero(np.asarray(p1.tables.values)))
    stance = spec.stance_index("one_foot")
    states, _ = sample_initial_states(exp.start, jax.random.key(3), (5,))
    states = jax.tree.map(np.asarray, states)
    states = states.replace(c1=np.full(5, spec.stances[stance].contact, np.int32))  # all pivot on the one-foot toe
    a, b = p1.plan(states), p2.plan(states)
    out["dp_parts_equal"] = bool(np.array_equal(a.parts, b.parts))
    out["dp_landed"] = int(np.count_nonzero(a.parts >= 0))
    out["dp_actions"] = max_diff(a.actions, b.actions)
    three = jax.tree.map(lambda x: x[:3], states)
    c = p2.plan(three)
    out["padding_parts_equal"] = bool(np.array_equal(c.parts, a.parts[:, :3]))  # plans are time-major (K, B)
    out["padding_actions"] = max_diff(c.actions, jax.tree.map(lambda x: x[:, :3], a.actions))
    lap("dp")

    # One training iteration: K = 3 rollouts (padded to 4), minibatches of 5 (padded to 6).
    config = LearnerConfig(rollouts=3, minibatch=5, critic_updates=3, actor_updates=3, buffer_size=1000)
    tuples = experience(p1, states)
    net = exp.net
    ts = learner.init_state(net, config, jax.random.key(0), tuples)
    key = jax.random.key(7)
    r1, m1 = learner.make_iteration(net, model, exp.start, config, exp.depth, one)(jax.tree.map(jnp.copy, ts), key)
    r2, m2 = learner.make_iteration(net, model, exp.start, config, exp.depth, two)(sharding.replicate(ts, two),
                                                                                    sharding.replicate_key(key, two))
    out["train_buffer"] = max_diff(r1.buffer, r2.buffer)
    out["train_buffer_size"] = [int(r1.buffer.size), int(r2.buffer.size), len(tuples["reward"])]
    out["train_params"] = max_diff(r1.params, r2.params)
    out["train_param_scale"] = max(float(np.max(np.abs(np.asarray(x)))) for x in jax.tree.leaves(r1.params))
    out["train_update"] = max_diff(r1.params, ts.params)
    out["train_metrics"] = max_diff(m1, m2)
    lap("train")

    # A small MJX sweep: the push phase of 3 scenarios (padded to 4 on two devices).
    scene = exp.body.scene
    stance, push = np.asarray([0, 1, 2], np.int32), np.asarray([3.0, 5.0, 6.0], np.float32)
    res = []
    for mesh in (one, two):
        (st, f), n = sharding.put_batch((stance, push), mesh)
        sims, s0 = falls.push_phase(scene, st, f)
        res.append(jax.tree.map(lambda x: np.asarray(x)[:n], (s0, sims.meter.max_window, sims.data.qpos)))
    out["mjx_state"] = max_diff(res[0][0], res[1][0])
    out["mjx_impulse"] = max_diff(res[0][1], res[1][1])
    out["mjx_qpos"] = max_diff(res[0][2], res[1][2])
    lap("mjx")
    return out


if __name__ == "__main__":
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
    print("RESULT " + json.dumps(main(sys.argv[1])))
