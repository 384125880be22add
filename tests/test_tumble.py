"""The tumble measure (``rollout.tilt_step``, ``rollout.tumbled``): the torso's turn past upside down about any
horizontal axis. Synthetic orientations of the torso, stepped as a fall would turn it."""

import types

import jax.numpy as jnp
import numpy as np
import pytest

from fallmace.body import rollout


def _rot(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


SCENE = types.SimpleNamespace(torso_body=0, forward=np.array([1.0, 0, 0]), up=np.array([0, 0, 1.0]))


def _turn(axis, angles):
    """The tilt vector, the max tilt and the max pitch along a turn of the torso by ``angles`` about ``axis``."""
    tilt, max_tilt, pitch, max_pitch = jnp.zeros(2), 0.0, 0.0, 0.0
    for a in angles:
        d = types.SimpleNamespace(xmat=jnp.asarray(_rot(axis, a)[None], jnp.float32))
        tilt = rollout.tilt_step(SCENE, d, tilt)
        pitch = float(rollout.unwrap_step(pitch, rollout.torso_pitch(SCENE, d)))
        max_tilt, max_pitch = max(max_tilt, float(jnp.linalg.norm(tilt))), max(max_pitch, pitch)
    return np.asarray(tilt), max_tilt, max_pitch


def test_a_forward_fall_tilts_as_it_pitches_and_tumbles_past_upside_down():
    """About the left axis (y): forward positive. The tilt is (pitch, 0) through upside down and past it."""
    for end in (np.pi / 2, 0.9 * np.pi, 1.3 * np.pi):
        tilt, max_tilt, max_pitch = _turn([0, 1, 0], np.linspace(0, end, 200))
        np.testing.assert_allclose(tilt, [end, 0], atol=1e-4)
        assert max_tilt == pytest.approx(max_pitch, abs=1e-4)
        assert bool(rollout.tumbled(max_tilt)) == (end > np.pi)


@pytest.mark.parametrize("axis,name", [([1, 0, 0], "sideways roll"), ([0, -1, 0], "backward"), ([1, 1, 0], "diagonal")])
def test_a_turn_past_upside_down_about_any_horizontal_axis_tumbles(axis, name):
    _, max_tilt, max_pitch = _turn(axis, np.linspace(0, 1.25 * np.pi, 250))
    assert rollout.tumbled(max_tilt), name
    assert max_tilt == pytest.approx(1.25 * np.pi, abs=1e-3)
    assert not rollout.tumbled(max_pitch) or name == "diagonal"  # the forward pitch alone misses these


def test_leaning_far_and_coming_back_the_same_way_is_no_tumble():
    angles = np.concatenate([np.linspace(0, 0.95 * np.pi, 200), np.linspace(0.95 * np.pi, 0.4 * np.pi, 100)])
    for axis in ([1, 0, 0], [0, 1, 0], [1, -2, 0]):
        tilt, max_tilt, _ = _turn(axis, angles)
        assert max_tilt == pytest.approx(0.95 * np.pi, abs=1e-3) and not rollout.tumbled(max_tilt)
        assert np.linalg.norm(tilt) == pytest.approx(0.4 * np.pi, abs=1e-3)
