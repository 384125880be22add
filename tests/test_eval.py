"""eval.py on a tiny trained run: every output, consistency with the per-case CSV, replay, refused inputs."""

import csv
import json

import numpy as np
import pytest
from tiers import slow_fixture

import eval as eval_cli
from fallmace import paper
from fallmace.evaluation.cases import read_cases
from fallmace.experiment import load_run, read_config
from fallmace.model.fall import replay

OUTPUTS = ("summary.json", "cases.csv", "reward_histogram.png", "impulse_vs_dtheta1.png", "strategies.csv", "report.md",
           "sweep.csv", "sweep.png", "tail.csv")


@slow_fixture(scope="module")
def evaluated(tiny_run, table_cache):
    run_dir, _ = tiny_run
    eval_dir = eval_cli.main(eval_cli.parse_cli([str(run_dir), "--n-cases", "40", "--stance-cases", "40", "--sweep",
                                                 "--sweep-dtheta1", "1.0", "3.0",
                                                 "--sweep-states", "6", "--timing-repeats", "3",
                                                 "--cache-dir", str(table_cache)]))
    return run_dir, eval_dir, table_cache


def test_every_output_is_written_and_the_summary_matches_the_cases(evaluated):
    run_dir, eval_dir, _ = evaluated
    assert eval_dir == run_dir / "eval"
    for name in OUTPUTS:
        assert (eval_dir / name).is_file() and (eval_dir / name).stat().st_size > 0, name
    s = json.loads((eval_dir / "summary.json").read_text())
    for key in ("n_cases", "policy_mean_reward", "dp_mean_reward", "policy_mean_max_impulse", "dp_mean_max_impulse",
                "policy_win_rate", "different_sequence_wins", "policy_query_s", "dp_query_s", "dp_tables_s", "speedup", "device"):
        assert key in s, key
    with (eval_dir / "cases.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert s["n_cases"] == len(rows) == 40
    col = lambda name: np.array([float(r[name]) for r in rows])  # noqa: E731
    pr, dr = col("policy_min_reward"), col("dp_min_reward")
    assert s["policy_mean_reward"] == pytest.approx(pr.mean(), abs=1e-6)
    assert s["dp_mean_reward"] == pytest.approx(dr.mean(), abs=1e-6)
    assert s["policy_mean_max_impulse"] == pytest.approx(col("policy_max_impulse").mean(), abs=1e-6)
    assert s["dp_mean_max_impulse"] == pytest.approx(col("dp_max_impulse").mean(), abs=1e-6)
    np.testing.assert_allclose(pr, 1 / (1 + col("policy_max_impulse")), rtol=1e-6)
    wins = pr > dr + 1e-6
    assert s["policy_win_rate"] == pytest.approx(wins.mean())
    other = np.array([r["policy_sequence"] != r["dp_sequence"] for r in rows])
    assert s["different_sequence_wins"] == int((wins & other).sum())
    torso = {m: np.array([r[f"{m}_sequence"].endswith("torso") for r in rows]) for m in ("policy", "dp")}
    assert s["policy_torso_rate"] == pytest.approx(torso["policy"].mean())
    assert s["dp_torso_rate"] == pytest.approx(torso["dp"].mean())
    assert s["policy_torso_where_dp_avoids_it"] == int((torso["policy"] & ~torso["dp"]).sum())
    assert s["fallback_torso_rate"] == pytest.approx((torso["policy"] & torso["dp"]).mean())
    assert s["fallback_torso_rate"] <= s["dp_torso_rate"]
    took = torso["policy"] & ~torso["dp"]
    assert s["fallback_mean_max_impulse"] == pytest.approx(
        np.where(took, col("dp_max_impulse"), col("policy_max_impulse")).mean(), abs=1e-6)
    assert s["speedup"] == pytest.approx(s["dp_query_s"] / s["policy_query_s"])
    assert s["dp_tables_s"] > 0 and s["policy_query_s"] > 0
    # The tail by stance: each stance's own held-out states, the policy's and DP's torso endings.
    with (eval_dir / "tail.csv").open() as fh:
        tail = list(csv.DictReader(fh))
    assert [r["stance"] for r in tail] == ["two_feet", "unbalanced", "one_foot"] and s["tail"][0]["n_cases"] == 40
    for r in tail:
        for m in ("policy", "dp"):
            assert 0.0 <= float(r[f"{m}_torso_rate"]) <= 1.0 and 0.0 < float(r[f"{m}_mean_reward"]) <= 1.0
        assert int(r["policy_torso_where_dp_avoids_it"]) <= round(40 * float(r["policy_torso_rate"]))
    assert "The tail by stance" in (eval_dir / "report.md").read_text()
    with (eval_dir / "sweep.csv").open() as fh:
        sweep = list(csv.DictReader(fh))
    assert len(sweep) == 3 * 2 and {r["stance"] for r in sweep} == {"two_feet", "unbalanced", "one_foot"}
    with (eval_dir / "strategies.csv").open() as fh:
        strat = list(csv.DictReader(fh))
    assert [(r["stance"], r["method"]) for r in strat][:2] == [("two_feet", "policy"), ("two_feet", "dp")] and len(strat) == 6
    assert "| mean reward |" in (eval_dir / "report.md").read_text()


def test_the_dp_fallback_runs_the_dps_plan_exactly_where_the_policy_alone_ends_on_the_torso(evaluated):
    """``compare.fallback_falls`` with an untrained policy (many torso endings): the DP's plan runs where the policy's
    ends on the torso and the DP's does not, the fallback ends on the torso only where both do, and its impulses are
    the DP's there and the policy's elsewhere; ``summarize`` reports the same figures."""
    import jax

    from fallmace.evaluation import compare
    from fallmace.model.initial import fixed_states

    run_dir, _, cache = evaluated
    exp = load_run(run_dir, str(cache)).experiment
    params = exp.net.init(jax.random.PRNGKey(3))
    states = fixed_states(exp.start, 11, 60)
    both = compare.evaluate_both(exp, params, states)
    falls, use = compare.fallback_falls(exp, params, states)
    p, d = (np.asarray(both[m].fall.failed) for m in ("policy", "dp"))
    assert (p & ~d).sum() >= 3  # the untrained policy ends falls on the torso that the DP stops
    np.testing.assert_array_equal(use, p & ~d)
    np.testing.assert_array_equal(np.asarray(falls.fall.failed), p & d)
    np.testing.assert_allclose(falls.max_impulse, np.where(use, both["dp"].max_impulse, both["policy"].max_impulse),
                               rtol=1e-5, atol=1e-6)
    s = compare.summarize(exp.spec.part_names, both["policy"], both["dp"])
    assert s["fallback_torso_rate"] == pytest.approx(np.mean(p & d)) and s["fallback_dp_share"] == pytest.approx(use.mean())
    assert s["fallback_mean_max_impulse"] == pytest.approx(float(falls.max_impulse.mean()), rel=1e-5)


def test_replaying_the_cases_reproduces_their_impulses(evaluated):
    run_dir, eval_dir, cache = evaluated
    exp = load_run(run_dir, str(cache)).experiment
    states, plans = read_cases(eval_dir / "cases.csv", exp.spec.part_names)
    for method, (parts, actions, max_impulse) in plans.items():
        fall = replay(exp.model, states, parts, actions)
        np.testing.assert_allclose(np.asarray(fall.max_impulse), max_impulse, rtol=1e-5, atol=1e-6, err_msg=method)


def test_dp_side_equals_the_planner(evaluated):
    run_dir, eval_dir, cache = evaluated
    exp = load_run(run_dir, str(cache)).experiment
    planner = exp.planner
    states, plans = read_cases(eval_dir / "cases.csv", exp.spec.part_names)
    own = planner.replay(states, planner.plan(states))
    np.testing.assert_allclose(plans["dp"][2], np.asarray(own.max_impulse), rtol=1e-5, atol=1e-6)
    k = planner.depth
    np.testing.assert_array_equal(plans["dp"][0][:k], planner.plan(states).parts)  # time-major (K, B)
    assert (plans["dp"][0][k:] == -1).all()  # the padding to the policy's depth


SHARED = ("n_cases", "policy_mean_reward", "dp_mean_reward", "policy_mean_max_impulse", "dp_mean_max_impulse", "policy_win_rate",
          "different_sequence_wins", "ties")


def test_train_and_eval_summaries_agree(tiny_run, table_cache, tmp_path):
    """train.py's summary.json and eval.py's on the same run and the same held-out states (seed 2018, the run's n_test):
    both are ``compare.summarize`` of the same falls (train.py's parameters in memory, eval.py's read back from
    policy.npz), so the shared figures agree to float rounding (1e-6)."""
    run_dir, _ = tiny_run
    n_test = read_config(run_dir).n_test
    args = [str(run_dir), "--n-cases", str(n_test), "--stance-cases", "0", "--seed", str(paper.TEST_SEED), "--no-time-tables",
            "--timing-repeats", "1",
            "--cache-dir", str(table_cache), "--out", str(tmp_path / "eval")]
    out = eval_cli.main(eval_cli.parse_cli(args))
    trained = json.loads((run_dir / "summary.json").read_text())
    evaluated = json.loads((out / "summary.json").read_text())
    assert trained["n_cases"] == evaluated["n_cases"] == n_test
    for key in SHARED:
        assert evaluated[key] == pytest.approx(trained[key], rel=1e-6, abs=1e-9), key


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("case, message", [
    ("missing", "missing field"), ("shape", "1-D array"), ("nan", "theta1 must be finite"),
    ("c1", "c1 must be an integer part index"),
    ("nofile", "no such file"), ("garbage", "not an .npz archive"),
])
def test_malformed_states_are_refused(evaluated, tmp_path, case, message):
    run_dir, _, cache = evaluated
    ok = dict(c1=np.array([0, 1]), theta1=np.array([0.05, 0.1]), dtheta1=np.array([1.0, 2.0]), r1=np.array([0.19, 0.18]))
    path = tmp_path / "states.npz"
    if case == "missing":
        _write(path, **{k: v for k, v in ok.items() if k != "r1"})
    elif case == "shape":
        _write(path, **ok | {"dtheta1": np.ones((2, 2))})
    elif case == "nan":
        _write(path, **ok | {"theta1": np.array([0.1, np.nan])})
    elif case == "c1":
        _write(path, **ok | {"c1": np.array([0, 99])})
    elif case == "garbage":
        path.write_bytes(b"not an npz")
    else:
        path = tmp_path / "absent.npz"
    with pytest.raises(SystemExit, match=message):
        eval_cli.main(eval_cli.parse_cli([str(run_dir), "--states", str(path), "--cache-dir", str(cache), "--no-time-tables",
                                          "--timing-repeats", "1", "--out", str(tmp_path / "out")]))


def test_given_states_are_evaluated(evaluated, tmp_path):
    run_dir, _, cache = evaluated
    path = _write(tmp_path / "s.npz", c1_name=np.array(["r_toe", "toes", "toes"]), theta1=np.array([0.09, -0.2, 0.0]),
                  dtheta1=np.array([2.0, 3.0, 1.5]), r1=np.array([0.19, 0.18, 0.18]))
    out = eval_cli.main(eval_cli.parse_cli([str(run_dir), "--states", str(path), "--cache-dir", str(cache), "--no-time-tables",
                                            "--stance-cases", "0", "--timing-repeats", "1", "--out", str(tmp_path / "out")]))
    s = json.loads((out / "summary.json").read_text())
    assert s["n_cases"] == 3 and s["dp_tables_s"] is None
    assert "tail" not in s and not (out / "tail.csv").exists()  # --stance-cases 0 skips the tail


def test_unknown_run_directory_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="not a run directory"):
        eval_cli.main(eval_cli.parse_cli([str(tmp_path / "nothing")]))
