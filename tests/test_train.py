"""train.py end to end on a tiny budget: outputs, the resume after a crash that left rows past its checkpoint
(the lifecycle's rules for every trainer: tests/test_lifecycle.py)."""

import json

import numpy as np
import pytest
import scale_jobs

import train
from fallmace.learning import learner


def tiny(tmp_path, cache, name, *extra):
    # The same settings as conftest.tiny_run: the resume test compares against that run.
    return train.parse_cli([*scale_jobs.TINY, "--out-dir", str(tmp_path), "--run-name", name, "--cache-dir", str(cache), *extra])


def leaves(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files if k != "__meta__"}


@pytest.fixture(scope="module")
def full_run(tiny_run):
    return tiny_run


def test_run_directory_holds_everything(full_run):
    run_dir, _ = full_run
    for name in ("config.json", "dp_experience.npz", "metrics.jsonl", "training_curve.png", "checkpoint.npz", "policy.npz",
                 "summary.json"):
        assert (run_dir / name).is_file(), name
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and "eval_reward" in rows[1]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["n_cases"] == 20 and summary["iterations"] == 4 and summary["seeds_trained"] == 1
    # The rates are counts over the 20 held-out cases; wins with another sequence are wins; wins and ties exclude each other.
    wins = summary["policy_win_rate"] * 20
    assert wins == pytest.approx(round(wins), abs=1e-9) and summary["different_sequence_wins"] <= round(wins)
    assert summary["policy_win_rate"] + summary["ties"] <= 1 + 1e-9
    # Jensen: a mean of 1 / (1 + j) is at least 1 / (1 + the mean of j): rewards and impulses belong together.
    for method in ("policy", "dp", "untrained"):
        assert summary[f"{method}_mean_reward"] >= 1 / (1 + summary[f"{method}_mean_max_impulse"]) - 1e-6, method
    assert summary["parameters"] == 290_784
    assert json.loads((run_dir / "config.json").read_text())["learner"]["iterations"] == 4


def interrupted_at(real, iteration: int):
    """``learner.make_iteration`` whose iterations raise KeyboardInterrupt (train's Ctrl-C path, which writes a
    checkpoint) once the state reaches ``iteration``."""

    def make(*args, **kwargs):
        step = real(*args, **kwargs)

        def wrapped(state, key):
            if int(state.iteration) == iteration:
                raise KeyboardInterrupt
            return step(state, key)

        return wrapped

    return make


def metrics_rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_resume_after_a_crash_writes_each_iteration_once(full_run, table_cache, monkeypatch):
    """A run dies after its checkpoint at iteration 2 with rows of later iterations already in metrics.jsonl, the last
    one torn (killed mid-write). The resume (``infra.run.truncate_metrics``) drops them and runs iterations 3 and 4
    again: one row per iteration, each equal to the uninterrupted run's."""
    full_dir, out = full_run
    real = learner.make_iteration
    monkeypatch.setattr(learner, "make_iteration", interrupted_at(real, 2))  # checkpoint at iteration 2
    with pytest.raises(KeyboardInterrupt):
        train.main(tiny(out, table_cache, "crash"))
    crash = out / "crash"
    meta = json.loads(str(np.load(crash / "checkpoint.npz")["__meta__"]))
    assert [r["iteration"] for r in metrics_rows(crash)] == [1, 2] and len(meta["extra"]["history"]) == 2
    # What the crash left behind: the row of iteration 3 (after the checkpoint) and half a row of iteration 4.
    stale = metrics_rows(crash)[-1] | {"iteration": 3, "critic_loss": -1.0}
    with (crash / "metrics.jsonl").open("a") as f:
        f.write(json.dumps(stale) + "\n" + json.dumps(stale | {"iteration": 4})[:25])
    monkeypatch.setattr(learner, "make_iteration", real)
    train.main(train.parse_cli(["--resume", str(crash), "--cache-dir", str(table_cache), "--no-progress"]))
    rows, full = metrics_rows(crash), metrics_rows(full_dir)
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    assert rows[2].get("critic_loss") != -1.0  # the stale row is gone, not kept beside the new one
    for got, want in zip(rows, full, strict=True):
        assert got.keys() == want.keys() and got == pytest.approx(want, rel=1e-6), got["iteration"]


@pytest.mark.slow
def test_short_training_reaches_the_dp(tmp_path, table_cache):
    """80 iterations on the quick preset (seeded with 500 DP tuples): on 100 held-out states the policy beats the
    untrained one clearly and reaches 90% of the DP's mean reward with at most twice its mean max impulse."""
    run_dir = train.main(train.parse_cli(["--preset", "quick", "--out-dir", str(tmp_path), "--run-name", "short",
                                          "--cache-dir", str(table_cache), "--learner.iterations", "80",
                                          "--learner.eval-every", "40", "--no-progress"]))
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["n_cases"] == 100
    assert s["policy_mean_reward"] >= s["untrained_mean_reward"] + 0.1, s
    assert s["policy_mean_reward"] >= 0.9 * s["dp_mean_reward"], s
    assert s["policy_mean_max_impulse"] <= 2.0 * s["dp_mean_max_impulse"], s
