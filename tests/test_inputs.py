"""Bad input at the boundaries: the numpy deployment policies and ``eval.py --states`` refuse it with one clear error
naming the field and the allowed range, and never return an action for it."""

import json
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fallmace.deploy.joint_policy import JOINT_POLICY_FORMAT, JointPolicy
from fallmace.deploy.policy import InputError, InputTypeError, Policy
from fallmace.evaluation.cases import outside_domain, read_states
from fallmace.infra.state_domain import check_fields

GOOD = dict(c1=0, theta1=0.1, dtheta1=2.0, r1=0.18, dr1=0.0, t=0.0)
"""A state in the domain: on the right toe, leaning forward, falling."""

BAD = {
    "theta1": [np.nan, np.inf, -np.inf, 3.0, -1.6, 1e30],
    "dtheta1": [np.nan, np.inf, -np.inf, 1e30, -2e3],
    "r1": [np.nan, np.inf, -0.1, 0.0, 11.0],
    "dr1": [np.nan, -np.inf, 1e4],
    "t": [np.nan, np.inf, -1.0],
    "c1": [-1, 9, 1.7, np.nan, 1e9],
}
"""Values outside each field's domain (c1: BioloidGP's 9 parts), the issue's cases among them."""

WRONG_TYPES = ["toes", True, None, object(), [0.1, "a"], 1j]
WRONG_TYPE_IDS = ["str", "bool", "None", "object", "list", "complex"]
"""Stable test ids (an object's repr differs between processes, which pytest-xdist's workers must not see)."""


@pytest.fixture(scope="module")
def policy(spec, model, tmp_path_factory):
    """An untrained export of BioloidGP's MACE network, read by the numpy deployment."""
    import jax

    from fallmace.learning import mace
    from fallmace.learning.checkpoint import export_policy

    net = mace.make_mace(model, spec.n_experts)
    path = tmp_path_factory.mktemp("policy") / "policy.npz"
    export_policy(path, jax.tree.map(np.asarray, net.init(jax.random.key(0))), spec, model, net)
    return Policy.load(path)


def test_a_good_state_gets_a_finite_action(policy):
    part, action = policy(**GOOD)
    assert -1 <= int(part) < len(policy.parts) and action.shape == (3,) and np.isfinite(action).all()
    # An integral float part index is the same index; an empty batch gets empty answers.
    np.testing.assert_array_equal(policy(**GOOD | {"c1": 0.0})[1], action)
    part, action = policy(**GOOD | {"theta1": np.zeros(0)})
    assert part.shape == (0,) and action.shape == (0, 3)


@pytest.mark.parametrize("field, value", [(f, v) for f, vs in BAD.items() for v in vs])
def test_each_bad_value_is_refused_naming_the_field_and_range(policy, field, value):
    """The issue's cases (NaN theta1 gave a part and a NaN action; inf, 1e30, negative r1 and theta1 = 3 plausible
    actions; c1 = -1 the last part, 1.7 part 1; -inf and c1 = 9 raw numpy errors): one InputError each."""
    allowed = {
        "theta1": r"\[-pi/2, pi/2\] rad",
        "dtheta1": r"\(-1000, 1000\) rad/s",
        "r1": r"\(0, 10\) m",
        "dr1": r"\(-1000, 1000\) m/s",
        "t": r"\[0, inf\) s",
        "c1": r"an integer part index in \[0, 9\) \(0 r_toe",
    }
    with pytest.raises(InputError, match=rf"^Policy: {field} must .*{allowed[field]}.*; got "):
        policy(**GOOD | {field: value})


@pytest.mark.parametrize("value", WRONG_TYPES, ids=WRONG_TYPE_IDS)
@pytest.mark.parametrize("field", ["c1", "theta1", "r1"])
def test_wrong_types_are_refused_as_type_errors(policy, field, value):
    with pytest.raises(InputTypeError, match=rf"^Policy: {field} must be ") as e:
        policy(**GOOD | {field: value})
    assert isinstance(e.value, TypeError) and isinstance(e.value, ValueError)


def test_shapes_that_do_not_broadcast_are_refused(policy):
    with pytest.raises(InputError, match=r"must broadcast to one batch shape; got shapes c1 \(\), theta1 \(2,\), dtheta1 \(3,\)"):
        policy(**GOOD | {"theta1": np.full(2, 0.1), "dtheta1": np.full(3, 2.0)})


finite_in = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731
states = st.fixed_dictionaries(
    {
        "c1": st.integers(0, 8),
        "theta1": finite_in(-np.pi / 2, np.pi / 2),
        "dtheta1": finite_in(-999, 999),
        "r1": finite_in(1e-3, 9.99),
        "dr1": finite_in(-999, 999),
        "t": finite_in(0, 1e3),
    }
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(state=states, n=st.integers(1, 5), field=st.sampled_from(sorted(BAD)), i=st.integers(0, 4), data=st.data())
def test_one_bad_entry_in_a_batch_refuses_the_whole_query(policy, state, n, field, i, data):
    """Property: any state of the domain gets a finite action of a real part (or -1); the same batch with one bad
    entry in one field raises an InputError naming that field and that entry, and returns nothing."""
    batch = {k: np.full(n, v) for k, v in state.items()}
    part, action = policy(**batch)
    assert part.shape == (n,) and ((part >= -1) & (part < 9)).all() and np.isfinite(action).all()
    i = i % n
    bad = data.draw(st.sampled_from(BAD[field]))
    col = batch[field].astype(float)
    col[i] = bad
    with pytest.raises(InputError, match=rf"^Policy: {field} must .* at index \({i},\) \(1 of {n} entries\)"):
        policy(**batch | {field: col})


def test_check_fields_returns_the_checked_arrays():
    out = check_fields(GOOD | {"c1": np.array([2.0, 3.0])}, 9)
    assert out["c1"].dtype == np.int64 and out["c1"].tolist() == [2, 3] and out["theta1"].dtype == np.float64


# ----------------------------------------------------------------------------- the joint-space policy


@pytest.fixture(scope="module")
def joint_policy():
    """A tiny joint-space export (3 observations, 2 actuators, one hidden layer) built in place."""
    rng = np.random.default_rng(0)
    arrays = {
        "obs_mean": np.zeros(3),
        "obs_std": np.ones(3),
        "w0": rng.normal(size=(3, 4)),
        "b0": np.zeros(4),
        "w1": rng.normal(size=(4, 4)),
        "b1": np.zeros(4),
    }
    meta = {
        "format": JOINT_POLICY_FORMAT,
        "n_layers": 2,
        "observation_size": 3,
        "action_size": 2,
        "action_scale": 0.5,
        "control_hz": 50,
        "ctrl_range": [[-1.0, 1.0], [-1.0, 1.0]],
    }
    return JointPolicy(arrays, meta)


def test_joint_policy_checks_its_observation_and_start_targets(joint_policy):
    targets = joint_policy.targets(np.array([0.1, -0.2, 0.3]), np.zeros(2))
    assert targets.shape == (2,) and np.isfinite(targets).all()
    for obs, error, message in [
        (np.array([0.1, np.nan, 0.3]), InputError, r"obs must be finite; got nan at index \(1,\) \(1 of 3 entries\)"),
        (np.array([0.1, np.inf, -np.inf]), InputError, r"obs must be finite; got inf at index \(1,\) \(2 of 3"),
        (np.zeros(4), InputError, r"obs must have 3 entries on its last axis .*; got shape \(4,\)"),
        (0.5, InputError, r"obs must have 3 entries"),
        ("obs", InputTypeError, r"obs must be a real array \(\.\.\., 3\)"),
        ([[0.1, 0.2, 0.3], [0.1]], InputTypeError, r"obs must be a real array"),
    ]:
        with pytest.raises(error, match="^JointPolicy: " + message):
            joint_policy.targets(obs, np.zeros(2))
    with pytest.raises(InputError, match=r"^JointPolicy: start_targets must be finite; got nan at index \(0,\)"):
        joint_policy.targets(np.zeros(3), np.array([np.nan, 0.0]))
    with pytest.raises(InputError, match=r"^JointPolicy: start_targets must have 2 entries"):
        joint_policy.targets(np.zeros(3), np.zeros(3))


# ----------------------------------------------------------------------------- eval.py --states


OK_STATES = dict(c1=np.array([0, 1]), theta1=np.array([0.05, 0.1]), dtheta1=np.array([1.0, 2.0]), r1=np.array([0.19, 0.18]))


@pytest.mark.parametrize(
    "case, message",
    [
        ("theta1 2-D", r"theta1 must be a 1-D array \(one row per state\); got shape \(1, 2\)"),
        ("empty", r"c1 is empty; the file must hold at least one state"),
        ("rows", r"dtheta1 has 3 rows, theta1 2; every field needs one row per state"),
        ("c1 -1", r"c1 must be an integer part index in \[0, 9\) \(0 r_toe.*; got -1 at index \(1,\) \(1 of 2 entries\)"),
        ("c1 1.7", r"c1 must be an integer part index in \[0, 9\).*; got 1.7 at index \(0,\)"),
        ("c1 names", r"c1 holds strings; give part indices in c1, or the part names in c1_name \(known: r_toe"),
        ("theta1 nan", r"theta1 must be finite and in \[-pi/2, pi/2\] rad .*; got nan at index \(1,\)"),
        ("text", r"not an .npz archive \(it is a text file\); write one named array per field with numpy.savez"),
        ("npy", r"not an .npz archive \(it is a single .npy array\)"),
        ("zip", r"not a readable .npz"),
    ],
)
def test_bad_states_files_are_refused_with_the_reason(spec, tmp_path, case, message):
    path = tmp_path / "states.npz"
    arrays = {
        "theta1 2-D": OK_STATES | {"theta1": np.zeros((1, 2))},
        "empty": {k: np.zeros(0) for k in OK_STATES},
        "rows": OK_STATES | {"dtheta1": np.ones(3)},
        "c1 -1": OK_STATES | {"c1": np.array([0, -1])},
        "c1 1.7": OK_STATES | {"c1": np.array([1.7, 0])},
        "c1 names": OK_STATES | {"c1": np.array(["r_toe", "toes"])},
        "theta1 nan": OK_STATES | {"theta1": np.array([0.1, np.nan])},
    }.get(case)
    if arrays is not None:
        np.savez(path, **arrays)
    elif case == "text":
        path.write_text("c1,theta1,dtheta1,r1\n0,0.1,2.0,0.18\n")
    elif case == "npy":
        with open(path, "wb") as f:
            np.save(f, np.zeros(3))
    else:  # a zip archive that is not an .npz of arrays
        import zipfile

        with zipfile.ZipFile(path, "w") as z:
            z.writestr("c1.npy", json.dumps([0]))
    with pytest.raises(ValueError, match=f"^--states {re.escape(str(path))}: {message}"):
        read_states(path, spec)


def test_states_outside_the_trained_domain_are_counted(spec, tmp_path):
    """dtheta1 <= 0 (scored a perfect stop) and r1 = 5 m on a 0.34 m robot used to pass without a word."""
    path = tmp_path / "states.npz"
    np.savez(
        path,
        c1=np.zeros(5, int),
        theta1=np.full(5, 0.1),
        dtheta1=np.array([2.0, -1.0, 0.0, 1.0, 3.0]),
        r1=np.array([0.18, 0.18, 5.0, 0.18, 0.01]),
    )
    states = read_states(path, spec)
    warnings = outside_domain(states, (0.05, 0.2))
    assert len(warnings) == 2
    assert warnings[0].startswith("2 of 5 states have dtheta1 <= 0")
    assert warnings[1].startswith("2 of 5 states have r1 outside the robot's range [0.05, 0.2] m")
    assert outside_domain(read_states(_saved(tmp_path / "ok.npz", OK_STATES), spec), (0.05, 0.2)) == []


def _saved(path, arrays):
    np.savez(path, **arrays)
    return path
