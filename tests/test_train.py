"""train.py end to end on a tiny budget: outputs, exact resume after Ctrl-C, refused checkpoints."""

import json

import numpy as np
import pytest

import scale_jobs
import train
from fallmace.learning import learner
from fallmace.learning.checkpoint import CheckpointError, load_checkpoint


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
    for name in ("config.json", "dp_experience.npz", "metrics.jsonl", "training_curve.png", "checkpoint.npz", "policy.npz", "summary.json"):
        assert (run_dir / name).is_file(), name
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4] and "eval_reward" in rows[1]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["n_cases"] == 20 and 0 <= summary["policy_win_rate"] <= 1
    assert summary["parameters"] == 290_784
    assert json.loads((run_dir / "config.json").read_text())["learner"]["iterations"] == 4


def test_interrupted_and_resumed_equals_uninterrupted(full_run, table_cache, monkeypatch):
    full_dir, out = full_run
    real = learner.make_iteration

    def interrupting(*args, **kwargs):
        step = real(*args, **kwargs)

        def wrapped(state, key):
            if int(state.iteration) == 2:
                raise KeyboardInterrupt
            return step(state, key)

        return wrapped

    monkeypatch.setattr(learner, "make_iteration", interrupting)
    with pytest.raises(KeyboardInterrupt):
        train.main(tiny(out, table_cache, "cut"))
    cut = out / "cut"
    meta = json.loads(str(np.load(cut / "checkpoint.npz")["__meta__"]))
    assert len(meta["extra"]["history"]) >= 1  # Ctrl-C left a usable checkpoint
    monkeypatch.setattr(learner, "make_iteration", real)
    train.main(train.parse_cli(["--resume", str(cut), "--cache-dir", str(table_cache), "--no-progress"]))
    a, b = leaves(full_dir / "checkpoint.npz"), leaves(cut / "checkpoint.npz")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_mismatched_or_corrupt_checkpoint_is_refused(full_run, tmp_path):
    run_dir, _ = full_run
    template_config = json.loads((run_dir / "config.json").read_text())
    from fallmace.infra.cli import from_dict

    config = from_dict(train.TrainConfig, template_config)
    other = json.loads(json.dumps(config.identity()))
    other["learner"]["learning_rate"] = 0.5
    with pytest.raises(CheckpointError, match="another configuration"):
        load_checkpoint(run_dir / "checkpoint.npz", None, other)
    bad = tmp_path / "checkpoint.npz"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="unreadable or corrupt"):
        load_checkpoint(bad, None, config.identity())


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
