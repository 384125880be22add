"""Scale-out: sharded runs equal unsharded ones (two forced host devices), padding, seeds, and two jax.distributed
processes training one tiny run. The subprocesses start when the tests are collected (``conftest``,
``scale_jobs.py``) and run alongside the rest of the suite."""

import json

import numpy as np
import pytest

from fallmace.infra import distributed, sharding


def test_padding_helpers():
    import jax

    mesh = sharding.make_mesh(jax.devices()[:1])
    assert sharding.padded_size(3, mesh) == 3 and sharding.padded_size(0, mesh) == 1
    x = {"a": np.arange(3.0), "b": np.arange(6).reshape(3, 2)}
    p = sharding.pad_batch(x, 5)
    np.testing.assert_array_equal(p["a"], [0, 1, 2, 0, 0])
    np.testing.assert_array_equal(p["b"][3:], [[0, 1], [0, 1]])
    placed, n = sharding.put_batch(x, mesh)
    assert n == 3 and placed["a"].shape == (3,)


def test_sharded_runs_equal_unsharded(scale_job):
    """DP tables (a two-level graph) and plans, one training iteration and an MJX push sweep on 1 and on 2 devices (XLA's forced
    host devices; ``sharded_worker.py``). Tolerances: DP values 1e-5 N s, plans identical; the training step's parameters
    1e-6 (its update is about 3e-4; the sharded gradient sums in another order), buffer identical; MJX abstract state
    1e-4, impulse 1e-5 N s, qpos 1e-5. A batch of 3 on 2 devices (padded to 4) gives the same 3 plans as on 1."""
    [(rc, log)] = scale_job.wait()
    lines = [line for line in log.splitlines() if line.startswith("RESULT ")]
    assert rc == 0 and lines, log[-3000:]
    r = json.loads(lines[-1][len("RESULT "):])
    assert r["devices"] == 2
    assert r["dp_table_cells"] > 0 and r["dp_landed"] > 0  # the comparison is not between empty results
    assert r["dp_tables"] < 1e-5 and r["dp_parts_equal"] and r["dp_actions"] < 1e-6
    assert r["padding_parts_equal"] and r["padding_actions"] < 1e-6
    assert r["train_buffer"] == 0.0 and r["train_buffer_size"][0] == r["train_buffer_size"][1] == r["train_buffer_size"][2] + 3
    assert r["train_update"] > 1e-5 and r["train_params"] < 1e-6 and r["train_metrics"] < 1e-5
    assert r["mjx_state"] < 1e-4 and r["mjx_impulse"] < 1e-5 and r["mjx_qpos"] < 1e-5


def test_two_processes_train_one_run_with_seeds(scale_job, tiny_run):
    """Two jax.distributed CPU processes (one device each) train a tiny 2-seed run; only process 0 writes, once."""
    results = scale_job.wait()
    assert all(rc == 0 for rc, _ in results), "\n----\n".join(log[-3000:] for _, log in results)
    run0 = scale_job.workdir / "p0" / "dist"
    for name in ("config.json", "checkpoint.npz", "policy.npz", "policy_seed0.npz", "policy_seed1.npz", "summary.json",
                 "metrics.jsonl"):
        assert (run0 / name).is_file(), name
    assert not (scale_job.workdir / "p1").exists()  # process 1 writes nothing, not even the directory
    summary = json.loads((run0 / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["devices"] == 2
    seeds = summary["seeds"]
    per = np.asarray(seeds["policy_mean_reward"])
    assert seeds["seeds"] == [0, 1] and len(per) == 2 and len(seeds["policy_win_rate"]) == 2
    # The spread is that of the per-seed rewards (sample standard deviation), and the two seeds trained apart.
    assert seeds["std"] == pytest.approx(np.std(per, ddof=1), abs=1e-9) and seeds["std"] > 0
    assert (seeds["mean"], seeds["min"], seeds["max"]) == pytest.approx((per.mean(), per.min(), per.max()))
    assert seeds["policy_mean_reward"][0] == pytest.approx(summary["policy_mean_reward"])
    assert seeds["policy_win_rate"][0] == pytest.approx(summary["policy_win_rate"])
    assert summary["parameters"] == 290_784
    rows = [json.loads(line) for line in (run0 / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and len(rows[1]["eval_reward_seeds"]) == 2
    # Seed 0 of the 2-seed run is the same training as the single-seed tiny run (the same seed and settings): its
    # exported parameters agree leaf by leaf to 1e-4 (4 iterations of 200 updates move them by up to ~0.05; vmapped
    # and sharded over two processes, the sums run in another order), and so does its held-out reward.
    with np.load(run0 / "policy_seed0.npz") as a, np.load(tiny_run[0] / "policy.npz") as b:
        leaves = [k for k in b.files if k.startswith(("critic", "actor"))]
        assert len(leaves) == 14
        for k in leaves:
            np.testing.assert_allclose(a[k], b[k], atol=1e-4, err_msg=k)
    single = json.loads((tiny_run[0] / "summary.json").read_text())
    assert seeds["policy_mean_reward"][0] == pytest.approx(single["policy_mean_reward"], abs=1e-3)


@pytest.mark.parametrize("env, message", [
    ({"FALLMACE_NUM_PROCESSES": "two"}, "FALLMACE_NUM_PROCESSES must be an integer"),
    ({"FALLMACE_NUM_PROCESSES": "0"}, "FALLMACE_NUM_PROCESSES must be an integer >= 1"),
    ({"FALLMACE_NUM_PROCESSES": "2", "FALLMACE_PROCESS_ID": "0"}, "FALLMACE_COORDINATOR must be host:port"),
    ({"FALLMACE_NUM_PROCESSES": "2", "FALLMACE_COORDINATOR": "h:1", "FALLMACE_PROCESS_ID": "2"},
     r"FALLMACE_PROCESS_ID must be an integer in \[0, 1\]"),
])
def test_bad_distributed_settings_are_named(env, message):
    with pytest.raises(ValueError, match=message):
        distributed.settings_from_env(env)


def test_no_distributed_settings_is_one_process():
    assert distributed.settings_from_env({}) is None and distributed.settings_from_env({"FALLMACE_NUM_PROCESSES": "1"}) is None
    assert distributed.settings_from_env({"FALLMACE_NUM_PROCESSES": "2", "FALLMACE_COORDINATOR": "h:1",
                                          "FALLMACE_PROCESS_ID": "1"}) == ("h:1", 2, 1)
