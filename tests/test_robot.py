"""Robot spec derived from the MJCF, the kinematic tables and their cache, and bad robot folders."""

import shutil

import numpy as np
import pytest

from fallmace.config import TableConfig
from fallmace.model.feasibility import build_tables, load_tables
from fallmace.model.robot import ROBOTS_DIR, RobotSpecError, load_robot


def test_mass_and_inertia_match_design(spec):
    assert spec.mass == pytest.approx(1.077, rel=0.02)
    assert spec.inertia == pytest.approx(0.0093, rel=0.10)
    one_foot = spec.stances[spec.stance_index("one_foot")]
    assert one_foot.inertia == pytest.approx(0.0080, rel=0.10)


def test_stances_match_the_2015_numbers(spec):
    one = spec.stances[spec.stance_index("one_foot")]
    assert spec.part_names[one.contact] == "r_toe"
    assert one.theta1 == pytest.approx(0.085, abs=0.01) and one.r1 == pytest.approx(0.191, abs=0.005)
    two = spec.stances[spec.stance_index("two_feet")]
    assert spec.part_names[two.contact] == "toes"
    assert two.theta1 == pytest.approx(-0.20, abs=0.02) and two.r1 == pytest.approx(0.18, abs=0.01)
    # The toppling speed sqrt(2 g (1 - cos theta1) / r1) is about 1.5 rad/s, below N0's clip.
    assert np.sqrt(2 * 9.8 * (1 - np.cos(two.theta1)) / two.r1) == pytest.approx(1.5, abs=0.1)
    lean = spec.stances[spec.stance_index("unbalanced")]
    assert lean.theta1 > 0  # leaning forward: the COM is ahead of the toes


def test_body_part_distances_in_the_zero_pose(spec):
    dist = dict(zip(spec.part_names, np.hypot(*spec.zero_pose_points.T)))
    expected = {"r_toe": 0.18, "l_heel": 0.19, "knees": 0.08, "hands": 0.12, "elbows": 0.04, "head": 0.14}
    for part, d in expected.items():
        assert dist[part] == pytest.approx(d, abs=0.01), part


def test_graph(spec):
    names = spec.part_names
    assert names[: spec.n_experts] == ("r_toe", "r_heel", "l_toe", "l_heel", "knees", "elbows", "hands", "head")
    assert names[spec.n_experts:] == ("toes",)
    edges = {(names[a], names[b]) for a, b in spec.edges}
    assert ("toes", "knees") in edges and ("l_heel", "hands") in edges and ("hands", "r_heel") in edges
    assert not spec.successors[:, spec.part_index("toes")].any()  # pivot only
    assert not spec.successors[spec.part_index("r_heel")].any()
    assert len(edges) == 18


def test_theta2_hat_matches_the_2015_reference(spec):
    ref = {("r_toe", "l_heel"): 2.61, ("r_toe", "l_toe"): 1.99, ("r_toe", "hands"): 1.54,
           ("l_toe", "hands"): 2.69, ("hands", "head"): 1.48, ("head", "r_heel"): 0.63, ("knees", "hands"): 1.79}
    for (a, b), v in ref.items():
        assert spec.theta2_hat[spec.part_index(a), spec.part_index(b)] == pytest.approx(v, abs=0.05)


def test_tables_nonempty_and_ranges(spec, tables):
    assert tables.occupancy.shape == (18, 30, 30, 30)
    assert (tables.sizes > 0).all()
    assert (tables.theta2_range[:, 0] <= tables.theta2_range[:, 1]).all()
    assert (tables.theta2_range >= 0).all() and (tables.theta2_range <= 3.0).all()
    e = [tuple(x) for x in tables.edges].index((spec.part_index("l_heel"), spec.part_index("l_toe")))
    assert tables.theta2_range[e, 0] > 2.0  # 2015: l_heel -> l_toe only at theta2 in 2.11-3.04


@pytest.fixture()
def robot_copy(tmp_path):
    dst = tmp_path / "robot"
    shutil.copytree(ROBOTS_DIR / "bioloidgp", dst, ignore=shutil.ignore_patterns("source", "*.py"))
    mjcf = dst / "bioloidgp.xml"
    mjcf.write_text(mjcf.read_text().replace('meshdir="source"', f'meshdir="{ROBOTS_DIR / "bioloidgp" / "source"}"'))
    return dst


def test_cache_is_used_then_rebuilt_when_the_mjcf_changes(robot_copy, tmp_path):
    config = TableConfig(n_samples=500)
    cache = tmp_path / "cache"
    first = load_tables(load_robot(robot_copy), config, cache)
    second = load_tables(load_robot(robot_copy), config, cache)
    assert not first.from_cache and second.from_cache
    np.testing.assert_array_equal(first.occupancy, second.occupancy)
    mjcf = robot_copy / "bioloidgp.xml"
    mjcf.write_text(mjcf.read_text().replace('name="site_l_hand" pos="0 -0.11 0.01"', 'name="site_l_hand" pos="0 -0.13 0.01"'))
    changed = load_robot(robot_copy)
    third = load_tables(changed, config, cache)
    assert not third.from_cache and third.key != first.key
    assert not np.array_equal(third.occupancy, first.occupancy)


def test_corrupt_cache_is_rebuilt(spec, tmp_path):
    config = TableConfig(n_samples=300)
    tables = load_tables(spec, config, tmp_path)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(b"not a zip file")
    with pytest.warns(UserWarning, match="unreadable"):
        again = load_tables(spec, config, tmp_path)
    assert not again.from_cache
    np.testing.assert_array_equal(again.occupancy, tables.occupancy)


def test_tables_are_deterministic(spec):
    a = build_tables(spec, TableConfig(n_samples=200, seed=3))
    b = build_tables(spec, TableConfig(n_samples=200, seed=3))
    np.testing.assert_array_equal(a.occupancy, b.occupancy)


def test_folder_without_data_file(tmp_path):
    (tmp_path / "bot").mkdir()
    with pytest.raises(RobotSpecError, match="has no robot.toml"):
        load_robot(tmp_path / "bot")
    with pytest.raises(RobotSpecError, match="not found"):
        load_robot(tmp_path / "missing")


@pytest.mark.parametrize(
    "old, new, message",
    [
        ('r_heel = []', 'r_heel = ["wings"]', "unknown body part 'wings'"),
        ('elbows = ["head"]', 'elbows = ["head"]\nspine = ["head"]', "unknown body part 'spine'"),
        ('head = ["r_heel"]', 'head = ["r_heel", "hands"]', "cycle"),
        ('toes = ["knees", "hands", "head"]', 'toes = ["knees", "hands", "head"]\nhands = ["toes"]', "pivot_only"),
        ('sites = ["site_head"]', 'sites = ["site_nose"]', "site 'site_nose'"),
        ('contact = "r_toe"', 'contact = "tail"', "contact 'tail'"),
        ('stance = "one_foot"', 'stance = "handstand"', "not a stance"),
    ],
)
def test_bad_data_file(robot_copy, old, new, message):
    toml = robot_copy / "robot.toml"
    text = toml.read_text()
    assert old in text
    if "hands = " in new and "toes" in new:  # duplicate TOML keys are a parse error: replace the hands line
        text = text.replace('hands = ["elbows", "head", "r_heel"]', 'hands = ["elbows", "head", "r_heel", "toes"]')
    else:
        text = text.replace(old, new, 1)
    toml.write_text(text)
    with pytest.raises(RobotSpecError, match=message):
        load_robot(robot_copy)
