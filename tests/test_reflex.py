"""The fall reflex (``body.reflex``) and its cross-entropy search (``body.reflex_search``, ``train_reflex.py``)."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from fallmace.body import falls, reflex
from fallmace.body import reflex_search as rs


def _table(scene, kin, value: float, delays=(0.0, 0.1), trigger: str = "time") -> reflex.Reflex:
    s, g = len(scene.spec.stances), kin.lo.shape[0]
    return reflex.Reflex(poses=np.full((s, 2, g), value, np.float32), delays=np.tile(np.float32(delays), (s, 1)),
                         trigger=trigger)


# --- pure pieces: the schedule's targets, the CEM's sampling and refit --------------------------------------------------


def test_reflex_state_moves_only_the_groups_joints_by_their_offsets(scene, kin):
    """Keyframe targets are the start targets moved by +-offset on each group's actuators (mirror signs), nothing
    else; the starts are the delays' running sums, negative delays count as 0."""
    qpos0, ctrl0 = np.asarray(scene.stance_qpos[2], np.float32), np.asarray(scene.stance_ctrl[2], np.float32)
    g = kin.lo.shape[0]
    poses = np.zeros((2, g), np.float32)
    poses[1, 0] = 0.1  # the first group (the shoulders) by 0.1 rad
    st = reflex.reflex_state(kin, qpos0, ctrl0, poses, np.float32([-0.2, 0.05]))
    np.testing.assert_allclose(np.asarray(st.targets[0]), ctrl0, atol=1e-6)
    moved = np.asarray(st.targets[1]) - ctrl0
    adr = kin.group_qposadr[0][kin.group_qposadr[0] >= 0]
    acts = [a for a in range(len(kin.actuator_qposadr)) if kin.actuator_qposadr[a] in adr]
    assert len(acts) == 2
    np.testing.assert_allclose(np.abs(moved[acts]), 0.1, atol=1e-6)
    assert np.all(np.delete(moved, acts) == 0)
    np.testing.assert_allclose(np.asarray(st.starts), [0.0, 0.05], atol=1e-7)
    assert np.isinf(float(st.onset))


def test_sample_and_refit_follow_the_elites():
    """Candidate 0 is the mean; the refit takes the cheapest candidates' mean, and its deviation is the smoothed one,
    floored."""
    cfg = rs.ReflexConfig(population=6, elites=2, smoothing=0.5)
    g = rs.Gaussian(mean=np.zeros((1, 3)), std=np.ones((1, 3)))
    params = rs.sample(g, jax.random.PRNGKey(0), 6)
    assert params.shape == (1, 6, 3) and np.all(params[0, 0] == 0)
    costs = np.array([[5.0, 1.0, 4.0, 0.5, 3.0, 2.0]])
    new = rs.refit(g, params, costs, cfg, floor=np.full((1, 3), 0.9))
    elite = params[0, [3, 1]]
    np.testing.assert_allclose(new.mean[0], elite.mean(0))
    np.testing.assert_allclose(new.std[0], np.maximum(0.5 + 0.5 * elite.std(0), 0.9))
    x = np.arange(2 * 4 + 2, dtype=np.float32) - 9  # 2 keyframes x 4 groups, then 2 delays (-1 and 0)
    r = rs.unpack(x, 2, 4)
    assert r.poses.shape == (2, 4) and np.all(np.asarray(r.delays) == 0)


def test_the_config_refuses_bad_values_by_name():
    with pytest.raises(ValueError, match="elites"):
        rs.ReflexConfig(population=4, elites=4)
    with pytest.raises(ValueError, match="falls must equal eval_falls"):
        rs.ReflexConfig(fixed_falls=True, falls=3, eval_falls=2)
    with pytest.raises(ValueError, match="duration_s"):
        rs.ReflexConfig(duration_s=0.1)
    with pytest.raises(ValueError, match="trigger must be one of"):
        rs.ReflexConfig(trigger="sound")
    g = rs.initial(rs.ReflexConfig(trigger="pitch", init_pitch=(0.2, 0.3), init_pitch_std=0.1), 3, 8)
    np.testing.assert_allclose(g.mean[:, -2:], [[0.2, 0.3]] * 3)
    np.testing.assert_allclose(g.std[:, -2:], 0.1)


def test_reflex_file_round_trips_and_refuses_what_does_not_fit(scene, kin, tmp_path):
    table = _table(scene, kin, 0.25)
    reflex.save(tmp_path / "r.npz", scene, kin, table, {"keyframes": 2})
    back, meta = reflex.load(tmp_path / "r.npz", scene)
    np.testing.assert_array_equal(back.poses, table.poses)
    assert meta["robot"] == "bioloidgp" and meta["keyframes"] == 2
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable or corrupt"):
        reflex.load(tmp_path / "bad.npz")
    other = dataclasses.replace(scene, spec=dataclasses.replace(scene.spec, name="op3"))
    reflex.save(tmp_path / "o.npz", other, kin, table)
    with pytest.raises(ValueError, match="written for robot 'op3'"):
        reflex.load(tmp_path / "o.npz", scene)
    from fallmace.infra.export_format import export_writer, read_export
    from fallmace.infra.storage import atomic_write

    arrays, meta = read_export(tmp_path / "r.npz")
    atomic_write(tmp_path / "s.npz", export_writer(arrays | {"poses": arrays["poses"][:, :, :3]}, meta))
    with pytest.raises(ValueError, match="do not fit"):
        reflex.load(tmp_path / "s.npz")


def test_the_numpy_schedule_gives_the_controllers_targets(scene, kin, tmp_path):
    """Export parity: at the stance's keyframe, the deployment's targets at each time equal the JAX controller
    state's keyframe targets; before the first keyframe the start targets; bad inputs are refused by name."""
    from fallmace.deploy.reflex import InputError, ReflexSchedule

    rng = np.random.default_rng(1)
    s, g = len(scene.spec.stances), kin.lo.shape[0]
    table = reflex.Reflex(poses=rng.normal(0, 0.4, (s, 2, g)).astype(np.float32),
                          delays=np.tile(np.float32([0.02, 0.1]), (s, 1)))
    reflex.save(tmp_path / "r.npz", scene, kin, table)
    sched = ReflexSchedule.load(tmp_path / "r.npz")
    assert sched.trigger == "time"
    for i, name in enumerate(sched.stances):
        ctrl = np.asarray(scene.stance_ctrl[i])
        st = reflex.reflex_state(kin, scene.stance_qpos[i], ctrl, table.poses[i], table.delays[i])
        assert [sched.keyframe(name, t) for t in (-0.1, 0.0, 0.05, 0.5)] == [-1, -1, 0, 1]
        np.testing.assert_allclose(sched.targets(name, ctrl, -1), ctrl)
        np.testing.assert_allclose(sched.targets(name, ctrl, 0), np.asarray(st.targets[0]), atol=1e-6)
        np.testing.assert_allclose(sched.targets(name, ctrl, 1), np.asarray(st.targets[1]), atol=1e-6)
    with pytest.raises(InputError, match="stance must be one of"):
        sched.targets("lying", ctrl, 0)
    with pytest.raises(InputError, match="start_targets must have shape"):
        sched.targets("one_foot", ctrl[:3], 0)
    with pytest.raises(InputError, match="reached must be in"):
        sched.targets("one_foot", ctrl, 2)
    with pytest.raises(InputError, match="seconds_since_fall"):
        sched.keyframe("one_foot", float("nan"))
    # A pitch-triggered reflex: keyframe k once the torso has pitched past the thresholds' running sum, latched.
    reflex.save(tmp_path / "p.npz", scene, kin, dataclasses.replace(table, delays=table.delays * 0 + np.float32([0.3, 0.4]),
                                                                    trigger="pitch"))
    sched = ReflexSchedule.load(tmp_path / "p.npz")
    assert sched.trigger == "pitch" and reflex.load(tmp_path / "p.npz", scene)[0].trigger == "pitch"
    assert [sched.keyframe("one_foot", 0.2, p) for p in (0.1, 0.3, 0.69, 0.71)] == [-1, 0, 0, 1]
    assert sched.keyframe("one_foot", -0.01, 1.0) == -1  # not before the fall is detected
    assert sched.keyframe("one_foot", 0.3, 0.1, reached=1) == 1  # a torso that swings back keeps its keyframe
    with pytest.raises(InputError, match="torso_pitch"):
        sched.keyframe("one_foot", 0.2)
    # A push-triggered one: keyframe k at the times' running sum after the push began, never before the onset.
    reflex.save(tmp_path / "q.npz", scene, kin, dataclasses.replace(table, trigger="push"))
    sched = ReflexSchedule.load(tmp_path / "q.npz")
    assert [sched.keyframe("one_foot", 0.0, seconds_since_push=t) for t in (0.01, 0.05, 0.13)] == [-1, 0, 1]
    assert sched.keyframe("one_foot", -0.01, seconds_since_push=0.5) == -1
    with pytest.raises(InputError, match="seconds_since_push"):
        sched.keyframe("one_foot", 0.2)


# --- the controller in MJX ----------------------------------------------------------------------------------------------


def test_the_reflex_waits_for_the_fall_and_zero_offsets_are_unplanned(scene, kin):
    """A reflex with no offsets is Unplanned (to float32 rounding: 4e-6 N s on the 6 N fall); a large one changes
    nothing where the push does not topple the robot (two feet, 1 N: the detector never fires) and changes the fall
    where it does (one foot, 6 N)."""
    start = falls.starts(scene, np.array([0, 2]), np.array([1.0, 6.0], np.float32))
    sims, _ = falls.push_starts(scene, start, 0.1)
    kw = {"duration_s": 0.9}
    base, _ = falls.unplanned_falls(scene, sims, **kw)
    zero, _ = reflex.reflex_falls(scene, kin, _table(scene, kin, 0.0), sims, start.stance, **kw)
    big, _ = reflex.reflex_falls(scene, kin, _table(scene, kin, 0.5, (0.0, 0.0)), sims, start.stance, **kw)
    np.testing.assert_allclose(np.asarray(zero.max_window_impulse), np.asarray(base.max_window_impulse), rtol=2e-5)
    assert float(base.max_window_impulse[0]) < 0.1  # two feet, 1 N: no fall
    np.testing.assert_allclose(float(big.max_window_impulse[0]), float(base.max_window_impulse[0]), rtol=1e-6)
    assert abs(float(big.max_window_impulse[1]) - float(base.max_window_impulse[1])) > 0.05
    # Pitch-triggered: thresholds of 0 rad start both keyframes at the onset, as the time reflex above does; a
    # threshold the torso never reaches leaves the fall Unplanned's.
    pitch = reflex.Reflex(poses=np.full((2, 2, kin.lo.shape[0]), 0.5, np.float32),
                          delays=np.float32([[0.0, 0.0], [9.0, 0.0]]), trigger="pitch")
    both = jax.tree.map(lambda x: x[np.array([1, 1])], sims)
    p, _ = reflex.reflex_falls(scene, kin, pitch, both, np.array([0, 1]), **kw)
    np.testing.assert_allclose(float(p.max_window_impulse[0]), float(big.max_window_impulse[1]), rtol=1e-5)
    np.testing.assert_allclose(float(p.max_window_impulse[1]), float(base.max_window_impulse[1]), rtol=2e-5)
    # Push-triggered: times already past at the onset start the keyframes at the onset, as the time reflex above.
    push = reflex.Reflex(poses=pitch.poses[:1], delays=np.float32([[0.0, 0.0]]), trigger="push")
    q, _ = reflex.reflex_falls(scene, kin, push, jax.tree.map(lambda x: x[1:], sims), np.array([0]), **kw)
    np.testing.assert_allclose(float(q.max_window_impulse[0]), float(big.max_window_impulse[1]), rtol=1e-5)


def test_a_tiny_search_beats_unplanned_and_its_run_resumes(tmp_path, scene, capsys):
    """train_reflex.py on one fixed fall per stance, 6 candidates, 2 iterations then resumed to 3: every file, one
    metrics line per iteration across the resume, and the schedule kept lowers the falls' mean cost against
    Unplanned's (the zero reflex) by at least 10% (measured: docs/reflex.md). Then a checkpoint of
    another configuration is refused, a bad command-line value is refused by name, and eval.py's loader reads the
    schedule (and refuses a missing one)."""
    import types

    from fallmace.apps import train_reflex
    from fallmace.evaluation.report import fall_reflex

    cfg = rs.ReflexConfig(iterations=2, population=6, elites=2, falls=1, eval_falls=1, fixed_falls=True, seed=3,
                          duration_s=1.2, progress=False, out_dir=str(tmp_path), run_name="r")
    run = train_reflex.main(cfg)
    for name in ("config.json", "metrics.jsonl", "checkpoint.npz", "reflex.npz", "reflex_curve.png", "summary.json"):
        assert (run / name).is_file(), name
    train_reflex.main(dataclasses.replace(cfg, iterations=3), resume=str(run), given=frozenset({"iterations"}))
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3] and all("val_cost" in r for r in rows)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations"] == 3 and len(summary["validation_reflex"]["max_impulse"]) == 3
    kept, base = np.mean(summary["validation_reflex"]["cost"]), np.mean(summary["validation_unplanned"]["cost"])
    with capsys.disabled():
        print(f"\ntiny reflex search: mean validation cost {base:.3f} (Unplanned) -> {kept:.3f}")
    assert kept < 0.9 * base, (kept, base)
    with pytest.raises(ValueError, match="another configuration"):
        train_reflex.load_checkpoint(run, dataclasses.replace(cfg, head_weight=0.5), 3, 18)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        train_reflex.parse_cli(["--population", "4", "--elites", "4"])
    assert "ReflexConfig.elites must be in [1, 3]; got 4" in capsys.readouterr().err
    fake = types.SimpleNamespace(experiment=types.SimpleNamespace(body=types.SimpleNamespace(scene=scene)))
    table = fall_reflex(fake, types.SimpleNamespace(reflex=str(run)))
    assert np.asarray(table.poses).shape == (3, 2, 8)
    with pytest.raises(SystemExit, match="--reflex"):
        fall_reflex(fake, types.SimpleNamespace(reflex=str(tmp_path / "none")))
