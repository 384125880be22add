"""N0, the push estimate, config validation, and the main job end to end."""

import pathlib

import jax
import numpy as np
import pytest

from fallmace.config import EvalConfig, ModelConfig, StartConfig, TableConfig
from fallmace.model.initial import make_start_distribution, one_stance, push_to_dtheta1, sample_initial_states


def test_n0_matches_its_definition(spec):
    states, stance = sample_initial_states(make_start_distribution(spec), jax.random.key(0), (30_000,))
    stance, s = np.asarray(stance), jax.tree.map(np.asarray, states)
    counts = np.bincount(stance, minlength=3) / len(stance)
    np.testing.assert_allclose(counts, 1 / 3, atol=0.015)
    for i, st in enumerate(spec.stances):
        sel = stance == i
        assert (s.c1[sel] == st.contact).all()
        assert s.theta1[sel].mean() == pytest.approx(st.theta1, abs=0.002)
        assert s.theta1[sel].std() == pytest.approx(0.02, rel=0.05)
        assert s.r1[sel].mean() == pytest.approx(st.r1, abs=5e-4)
        assert s.r1[sel].std() == pytest.approx(0.005, rel=0.05)
        lo, hi = st.dtheta1_range
        assert s.dtheta1[sel].min() >= lo - 1e-6 and s.dtheta1[sel].max() <= hi + 1e-6
    two = stance == spec.stance_index("two_feet")
    assert s.dtheta1[two].min() >= 1.6 - 1e-6
    # Unclipped part of N(2, 1): the median stays at 2 rad/s for the [0.2, 4] stances.
    assert np.median(s.dtheta1[~two]) == pytest.approx(2.0, abs=0.05)
    assert (s.dr1 == 0).all() and (s.t == 0).all()


def test_one_stance_is_n0_about_that_stance_alone(spec):
    """The tail's per-stance states: N0's spread about one stance, the same draw as N0's states of that stance."""
    dist = make_start_distribution(spec)
    for i, st in enumerate(spec.stances):
        states, stance = sample_initial_states(one_stance(dist, i), jax.random.key(1), (5_000,))
        s = jax.tree.map(np.asarray, states)
        assert (np.asarray(stance) == 0).all() and (s.c1 == st.contact).all()
        assert s.theta1.mean() == pytest.approx(st.theta1, abs=0.002) and s.r1.mean() == pytest.approx(st.r1, abs=5e-4)
        lo, hi = st.dtheta1_range
        assert s.dtheta1.min() >= lo - 1e-6 and s.dtheta1.max() <= hi + 1e-6


def test_push_estimate_scale(spec):
    # The rounded estimate of docs/model.md: about 0.5 F rad/s (a 0.25 m lever); the head is 0.32 m above the toes here.
    w = push_to_dtheta1(spec, "two_feet", 1.0)
    assert 0.4 < w < 0.8
    assert push_to_dtheta1(spec, "two_feet", 6.0) == pytest.approx(6 * w)


@pytest.mark.parametrize(
    "cls, kwargs, field",
    [(ModelConfig, dict(dt=-0.01), "ModelConfig.dt"), (ModelConfig, dict(integrator="leapfrog"), "ModelConfig.integrator"),
     (ModelConfig, dict(delta_min=2.0), "ModelConfig.delta_min"), (TableConfig, dict(r_bins=0), "TableConfig.r_bins"),
     (TableConfig, dict(theta2_max=4.0), "TableConfig.theta2_max"),
     (StartConfig, dict(r1_std=float("nan")), "StartConfig.r1_std"),
     (EvalConfig, dict(run_dir=pathlib.Path("runs/x"), fall_duration_s=0.1), "EvalConfig.fall_duration_s")],
)
def test_bad_config_names_field_and_range(cls, kwargs, field):
    """A config is validated when it is built: a bad value is refused there, with the field and its range."""
    with pytest.raises(ValueError, match=rf"{field} must be"):
        cls(**kwargs)


def test_main_job_help_documents_fields(capsys):
    import train

    with pytest.raises(SystemExit):
        train.parse_cli(["--help"])
    text = capsys.readouterr().out
    for flag in ("--model.rdot-max", "--tables.n-samples", "--start.dtheta1-mean", "--preset", "--learner.learning-rate",
                 "--resume"):
        assert flag in text
    assert "0.03" in text and "10000" in text


def test_train_config_refuses_bad_counts():
    import train

    with pytest.raises(ValueError, match="TrainConfig.n_tuples"):
        train.TrainConfig(n_tuples=0)
