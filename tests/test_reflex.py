"""The fall reflex (``reflex.controller``) and its cross-entropy search (``reflex.search``, ``fallmace reflex``)."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from fallmace.body import falls
from fallmace.config import BATCH_POSITION_RTOL as POSITION_RTOL
from fallmace.config import FallCostConfig, RunConfig
from fallmace.reflex import controller as reflex
from fallmace.reflex import search as rs


def _table(scene, kin, value: float, delays=(0.0, 0.1), trigger: str = "time") -> reflex.Reflex:
    s, g = len(scene.spec.stances), kin.lo.shape[0]
    return reflex.Reflex(poses=np.full((s, 2, g), value, np.float32), delays=np.tile(np.float32(delays), (s, 1)),
                         triggers=(trigger,))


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


def test_the_cost_adds_the_tumble_the_head_peak_and_the_head_parts_contact():
    """Per fall: max impulse + 1 N s per tumble + 0.01 N s per G + head_contact_weight x the head part's largest
    window, by hand; the stance figures count the falls whose head part touched."""
    inf = np.inf
    summary = falls.FallSummary(max_window_impulse=np.float32([0.5, 0.8]),
                                part_window_impulse=np.float32([[0.5, 0.0, 0.1], [0.6, 0.3, 0.8]]),
                                first_touch=np.float32([[0.3, inf, 0.9], [0.3, 0.5, 0.6]]), touching0=None,
                                peak_accel_g=np.float32([10.0, 20.0]), max_torso_pitch=np.float32([1.5, 3.5]),
                                max_torso_tilt=np.float32([1.5, 3.5]))
    cfg = rs.ReflexConfig(cost=FallCostConfig(tumble_penalty=1.0, head_weight=0.01, head_contact_weight=2.0))
    np.testing.assert_allclose(rs.cost(summary, cfg, 1), [0.5 + 0.1, 0.8 + 1.0 + 0.2 + 0.6], rtol=1e-6)
    np.testing.assert_allclose(rs.cost(summary, rs.ReflexConfig(), 1), [0.6, 2.0], rtol=1e-6)
    # 2 N s per rad past 1.0 rad: 0.5 rad and 2.5 rad over.
    over = rs.ReflexConfig(cost=FallCostConfig(tumble_penalty=1.0, head_weight=0.01, pitch_limit=1.0, pitch_weight=2.0))
    np.testing.assert_allclose(rs.cost(summary, over, 1), [0.6 + 1.0, 2.0 + 5.0], rtol=1e-6)
    tilted = rs.ReflexConfig(cost=FallCostConfig(tumble_penalty=1.0, head_weight=0.01, tilt_limit=1.0, tilt_weight=3.0))
    np.testing.assert_allclose(rs.cost(summary, tilted, 1), [0.6 + 1.5, 2.0 + 7.5], rtol=1e-6)
    # 0.7 N s once the head part (index 1) touched at all: the second fall's, at 0.5 s.
    touched = rs.ReflexConfig(cost=FallCostConfig(tumble_penalty=1.0, head_weight=0.01, head_touch_penalty=0.7))
    np.testing.assert_allclose(rs.cost(summary, touched, 1), [0.6, 2.0 + 0.7], rtol=1e-6)
    fig = rs.stance_figures(summary, cfg, 2, 1)
    assert fig["head_touched"] == [0, 1] and fig["tumbles"] == [0, 1]
    np.testing.assert_allclose(fig["head_contact"], [0.0, 0.3], atol=1e-7)
    for field in ("head_contact_weight", "head_touch_penalty"):
        with pytest.raises(ValueError, match=f"FallCostConfig.{field} must be in"):
            FallCostConfig(**{field: -1.0})
    old = {"tumble_penalty": 2.0, "head_weight": 0.0, "seed": 4}  # a config.json written before ReflexConfig.cost
    from fallmace.reflex.training import migrate_reflex

    assert migrate_reflex(old) == {"seed": 4, "cost": {"tumble_penalty": 2.0, "head_weight": 0.0}}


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
    # One trigger per stance: each stance's initial delays and deviations are its trigger's.
    g = rs.initial(rs.ReflexConfig(trigger="pitch,time,push", init_pitch=(0.2, 0.3), init_pitch_std=0.1,
                                   init_delays=(0.15, 0.1), init_delay_std=0.05), 3, 8)
    np.testing.assert_allclose(g.mean[:, -2:], [[0.2, 0.3], [0.15, 0.1], [0.15, 0.1]])
    np.testing.assert_allclose(g.std[:, -2:], [[0.1, 0.1], [0.05, 0.05], [0.05, 0.05]])
    with pytest.raises(ValueError, match="one per stance"):
        rs.initial(rs.ReflexConfig(trigger="pitch,time"), 3, 8)
    with pytest.raises(ValueError, match="trigger must be one of"):
        rs.ReflexConfig(trigger="pitch,,push")


def test_a_search_goes_on_from_a_reflex_of_fewer_keyframes(scene, kin, tmp_path):
    """``init_from`` a 2-keyframe reflex with 3 keyframes: its schedule, its last keyframe repeated and started at the
    configured delay after it; more keyframes than the search has, or another trigger, are refused."""
    g = kin.lo.shape[0]
    table = reflex.Reflex(poses=np.float32(np.random.default_rng(0).normal(0, 0.3, (3, 2, g))),
                          delays=np.tile(np.float32([0.05, 0.12]), (3, 1)), triggers=("time", "push", "push"))
    reflex.save(tmp_path / "r.npz", scene, kin, table)
    cfg = rs.ReflexConfig(keyframes=3, trigger="time,push,push", init_from=str(tmp_path / "r.npz"), init_delays=(0.0, 0.2))
    mean = rs.initial(cfg, 3, g, scene).mean
    np.testing.assert_allclose(mean[:, : 2 * g].reshape(3, 2, g), table.poses)
    np.testing.assert_allclose(mean[:, 2 * g: 3 * g], table.poses[:, 1])
    np.testing.assert_allclose(mean[:, 3 * g:], [[0.05, 0.12, 0.2]] * 3, rtol=1e-6)
    with pytest.raises(ValueError, match="or fewer keyframes"):
        rs.initial(dataclasses.replace(cfg, keyframes=1), 3, g, scene)
    with pytest.raises(ValueError, match="triggered by"):
        rs.initial(dataclasses.replace(cfg, trigger="time"), 3, g, scene)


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


def test_the_shipped_reflex_fits_its_robot_and_eval_finds_it(scene, tmp_path):
    from fallmace.deploy.reflex import ReflexSchedule
    from fallmace.evaluation.controllers import reflex_path

    path = reflex_path("robot", scene.spec.folder)
    assert path == scene.spec.folder / reflex.REFLEX_FILE
    table, meta = reflex.load(path, scene)  # refused if written for another robot, stance list or joint groups
    assert np.isfinite(table.poses).all() and (np.asarray(table.delays) >= 0).all()
    assert len(table.triggers) == len(scene.spec.stances) and set(table.triggers) <= {"time", "pitch", "push"}
    sched = ReflexSchedule.load(path)  # the numpy deployment reads the same file
    np.testing.assert_array_equal(sched.poses, table.poses)
    assert reflex_path(str(tmp_path), scene.spec.folder) == tmp_path / reflex.REFLEX_FILE
    with pytest.raises(ValueError, match="ships no reflex.npz"):
        reflex_path("robot", tmp_path)


def test_the_numpy_schedule_gives_the_controllers_targets(scene, kin, tmp_path):
    """Export parity: at the stance's keyframe, the deployment's targets at each time equal the JAX controller
    state's keyframe targets; before the first keyframe the start targets; bad inputs are refused by name."""
    from fallmace.deploy.reflex import InputError, ReflexSchedule
    from fallmace.infra.export_format import read_export

    rng = np.random.default_rng(1)
    s, g = len(scene.spec.stances), kin.lo.shape[0]
    table = reflex.Reflex(poses=rng.normal(0, 0.4, (s, 2, g)).astype(np.float32),
                          delays=np.tile(np.float32([0.02, 0.1]), (s, 1)))
    reflex.save(tmp_path / "r.npz", scene, kin, table)
    sched = ReflexSchedule.load(tmp_path / "r.npz")
    assert sched.triggers == ["time"] * s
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
                                                                    triggers=("pitch",)))
    sched = ReflexSchedule.load(tmp_path / "p.npz")
    assert sched.meta["trigger"] == "pitch" and sched.triggers == ["pitch"] * s
    assert reflex.load(tmp_path / "p.npz", scene)[0].triggers == ("pitch",) * s
    assert [sched.keyframe("one_foot", 0.2, p) for p in (0.1, 0.3, 0.69, 0.71)] == [-1, 0, 0, 1]
    assert sched.keyframe("one_foot", -0.01, 1.0) == -1  # not before the fall is detected
    assert sched.keyframe("one_foot", 0.3, 0.1, reached=1) == 1  # a torso that swings back keeps its keyframe
    with pytest.raises(InputError, match="torso_pitch"):
        sched.keyframe("one_foot", 0.2)
    # A push-triggered one: keyframe k at the times' running sum after the push began, never before the onset.
    reflex.save(tmp_path / "q.npz", scene, kin, dataclasses.replace(table, triggers=("push",)))
    sched = ReflexSchedule.load(tmp_path / "q.npz")
    assert [sched.keyframe("one_foot", 0.0, seconds_since_push=t) for t in (0.01, 0.05, 0.13)] == [-1, 0, 1]
    assert sched.keyframe("one_foot", -0.01, seconds_since_push=0.5) == -1
    with pytest.raises(InputError, match="seconds_since_push"):
        sched.keyframe("one_foot", 0.2)
    # One trigger per stance: the file lists them in stance order, each stance's keyframes follow its own clock.
    mixed = dataclasses.replace(table, triggers=("pitch", "push", "time"))
    reflex.save(tmp_path / "m.npz", scene, kin, mixed)
    sched = ReflexSchedule.load(tmp_path / "m.npz")
    assert sched.meta["trigger"] == ["pitch", "push", "time"] == sched.triggers
    assert reflex.load(tmp_path / "m.npz", scene)[0].triggers == mixed.triggers
    assert sched.keyframe("two_feet", 0.2, torso_pitch=0.01) == -1 and sched.keyframe("two_feet", 0.2, 0.05) == 0
    assert sched.keyframe("unbalanced", 0.0, seconds_since_push=0.13) == 1
    assert sched.keyframe("one_foot", 0.05) == 0
    for bad in (["pitch", "push"], "time,sound,push", 3):
        with pytest.raises(ValueError, match="trigger must be"):
            ReflexSchedule(read_export(tmp_path / "m.npz")[0], sched.meta | {"trigger": bad})


# --- the controller in MJX ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_reflex_waits_for_the_fall_and_zero_offsets_are_unplanned(scene, kin):
    """A reflex with no offsets is Unplanned (to float32 rounding: 4e-6 N s on the 6 N fall); a large one changes
    nothing where the push does not topple the robot (two feet, 1 N: the detector never fires) and changes the fall
    where it does (one foot, 6 N). The triggers, all in one batch (each fall indexes its own row of the table, so
    the rows may be any schedules): a pitch reflex whose thresholds are 0 rad, and a push reflex whose times have
    passed at the onset, both start their keyframes at the onset as the time reflex with 0 s delays does; a pitch
    threshold the torso never reaches leaves the fall Unplanned's."""
    start = falls.starts(scene, np.array([0, 2]), np.array([1.0, 6.0], np.float32))
    sims, _ = falls.push_starts(scene, start, 0.1)
    kw = {"duration_s": 0.9}
    base, _ = falls.unplanned_falls(scene, sims, **kw)
    g = kin.lo.shape[0]
    rows = [(0.0, (0.0, 0.1), "time"), (0.5, (0.0, 0.0), "time"), (0.5, (0.0, 0.0), "pitch"),
            (0.5, (9.0, 0.0), "pitch"), (0.5, (0.0, 0.0), "push")]
    table = reflex.Reflex(poses=np.stack([np.full((2, g), v, np.float32) for v, _, _ in rows]),
                          delays=np.float32([d for _, d, _ in rows]), triggers=tuple(t for _, _, t in rows))
    fall = np.array([0, 1, 0, 1, 1, 1, 1])  # which pushed fall: two feet 1 N (0) or one foot 6 N (1)
    row = np.array([0, 0, 1, 1, 2, 3, 4])  # which row of the table
    r, _ = reflex.reflex_falls(scene, kin, table, jax.tree.map(lambda x: x[fall], sims), row, **kw)
    got, unplanned = np.asarray(r.max_window_impulse), np.asarray(base.max_window_impulse)
    np.testing.assert_allclose(got[:2], unplanned, rtol=2e-5)  # zero offsets
    assert unplanned[0] < 0.1  # two feet, 1 N: no fall
    np.testing.assert_allclose(got[2], unplanned[0], rtol=1e-6)  # a large reflex that never fires
    assert abs(got[3] - unplanned[1]) > 0.05  # ... and one that does
    np.testing.assert_allclose(got[4], got[3], rtol=1e-5)  # pitch thresholds of 0 rad
    np.testing.assert_allclose(got[5], unplanned[1], rtol=2e-5)  # a pitch never reached
    np.testing.assert_allclose(got[6], got[3], rtol=1e-5)  # push times already past


@pytest.mark.slow
def test_a_tiny_search_beats_unplanned(tmp_path, scene, capsys):
    """fallmace reflex on one fixed fall per stance, 6 candidates, 2 iterations: every file, one metrics line per
    iteration, and the schedule kept lowers the falls' mean cost against Unplanned's (the zero reflex) by at least 10%
    (measured: docs/reflex.md). A bad command-line value is refused by name, and the evaluation's loader reads the
    schedule (and refuses a missing one). Its resume and refusals are tests/test_lifecycle.py's."""
    from fallmace.evaluation.controllers import Subject, load_reflex
    from fallmace.reflex import training

    cfg = rs.ReflexConfig(iterations=2, population=6, elites=2, falls=1, eval_falls=1, fixed_falls=True, seed=3,
                          duration_s=1.2, run=RunConfig(out_dir=tmp_path, run_name="r", progress=False))
    run = training.main(cfg)
    for name in ("config.json", "run.json", "metrics.jsonl", "checkpoint.npz", "reflex.npz", "reflex_curve.png",
                 "summary.json"):
        assert (run / name).is_file(), name
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2] and all("val_cost" in r for r in rows)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["iterations"] == 2 and len(summary["validation_reflex"]["max_impulse"]) == 3
    kept, base = np.mean(summary["validation_reflex"]["cost"]), np.mean(summary["validation_unplanned"]["cost"])
    with capsys.disabled():
        print(f"\ntiny reflex search: mean validation cost {base:.3f} (Unplanned) -> {kept:.3f}")
    assert kept < 0.9 * base, (kept, base)
    capsys.readouterr()
    with pytest.raises(SystemExit):
        training.parse_cli(["--population", "4", "--elites", "4"])
    assert "ReflexConfig.elites must be in [1, 3]; got 4" in capsys.readouterr().err
    subject = Subject(spec=scene.spec, scene=scene, kin=None, gravity=9.8, robot="bioloidgp")
    assert np.asarray(load_reflex(str(run), subject).inputs.poses).shape == (3, 2, 8)
    with pytest.raises(ValueError, match="reflex:"):
        load_reflex(str(tmp_path / "none"), subject)
    assert np.asarray(load_reflex("robot", subject).inputs.poses).shape == (3, 2, 8)  # the robot folder's
    # fallmace merge-reflex --remeasure measures the kept schedules again on the shared validation falls: six copies of the
    # run (one batch of the search's own size, so its compiled rollout serves) give the search's own figures back.
    import shutil

    from fallmace.reflex import merge as mr

    copies = [str(run)] + [str(shutil.copytree(run, tmp_path / f"copy{i}")) for i in range(5)]
    merged = mr.merge(mr.MergeReflexConfig(runs=tuple(copies), out=str(tmp_path / "merged"), remeasure=True))
    # Identical schedules at six rows of one batch: their costs agree within the position effect (docs/reflex.md,
    # "Batch position"), far inside the merge's tolerance, which therefore keeps the earliest run for every stance.
    costs = np.asarray([merged["selection_cost"][c] for c in copies])
    np.testing.assert_allclose(costs, np.broadcast_to(costs[0], costs.shape), rtol=POSITION_RTOL)
    assert merged["sources"] == [str(run)] * 3
    # The search measured the same falls in another batch: one fall's max impulse moves with its row by up to 0.3% on
    # a CPU, its head peak by up to 2% (benchmarks/batch_position.py).
    np.testing.assert_allclose(merged["validation_reflex"]["max_impulse"], summary["validation_reflex"]["max_impulse"],
                               rtol=POSITION_RTOL)
    np.testing.assert_allclose(merged["validation_reflex"]["head_peak_g"], summary["validation_reflex"]["head_peak_g"],
                               rtol=2.5 * POSITION_RTOL)
    assert merged["validation_reflex"]["tumbles"] == summary["validation_reflex"]["tumbles"]


def test_the_merge_takes_the_earliest_run_within_its_tolerance():
    """``merge_reflex.pick_runs``: per stance the earliest run whose cost is within the relative tolerance of the
    lowest; a later run wins only by more than it; tolerance 0 is the plain minimum; the close calls are listed."""
    from fallmace.reflex import merge as mr

    costs = np.array([[1.010, 0.50, 0.80],
                      [0.990, 0.40, 0.80],
                      [0.985, 0.45, 0.70]])
    pick, close = mr.pick_runs(costs, 0.02)  # stance 0: 0.99 and 0.985 within 2% of 0.985, 1.01 not
    assert pick.tolist() == [1, 1, 2] and close == [[2], [], []]
    pick, close = mr.pick_runs(costs, 0.0)
    assert pick.tolist() == [2, 1, 2] and close == [[], [], []]
    pick, _ = mr.pick_runs(np.array([[0.5, 0.5], [0.5, 0.5]]), 0.0)  # an exact tie: the earliest
    assert pick.tolist() == [0, 0]
    with pytest.raises(ValueError, match=r"MergeReflexConfig.tolerance must be in \[0.0, 0.5\]"):
        mr.MergeReflexConfig(runs=("a", "b"), out="c", tolerance=0.6)


def test_merge_takes_each_stance_from_the_run_best_on_the_shared_validation_falls(scene, kin, tmp_path):
    """fallmace merge-reflex on two hand-made runs: per stance the schedule (and trigger) of the run with the lower cost
    by the merge's own weights (hand-computed), the assembled file loads as one reflex; runs validated on other
    falls, an existing output, a missing file and too few runs are refused by name."""
    from fallmace.infra.cli import write_config
    from fallmace.reflex import merge as mr

    base = {"max_impulse": [0.8, 0.8, 1.2], "head_peak_g": [8.0, 9.0, 20.0], "tumbles": [0, 0, 0]}
    runs = {  # (trigger, offset, the kept schedule's validation figures per stance)
        "a": ("time", 0.1, {"max_impulse": [0.50, 0.70, 0.60], "head_peak_g": [8.0, 8.0, 8.0], "tumbles": [0, 0, 1]}),
        "b": ("pitch", 0.2, {"max_impulse": [0.45, 0.60, 0.65], "head_peak_g": [14.0, 8.0, 8.0], "tumbles": [0, 0, 0]}),
    }
    for name, (trigger, value, fig) in runs.items():
        d = tmp_path / name
        d.mkdir()
        write_config(rs.ReflexConfig(trigger=trigger, eval_falls=4), d / "config.json")
        (d / "summary.json").write_text(json.dumps({"validation_unplanned": base, "validation_reflex": fig}))
        reflex.save(d / reflex.REFLEX_FILE, scene, kin, _table(scene, kin, value, trigger=trigger))
    # Costs (impulse + 1.0 x tumbles / 4 + 0.01 x head): a 0.58 0.78 0.93, b 0.59 0.68 0.73 -> a, b, b.
    out = tmp_path / "m"
    summary = mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(out)))
    assert summary["triggers"] == ["time", "pitch", "pitch"]
    assert summary["sources"] == [str(tmp_path / "a"), str(tmp_path / "b"), str(tmp_path / "b")]
    np.testing.assert_allclose(summary["selection_cost"][str(tmp_path / "a")], [0.58, 0.78, 0.93], atol=1e-9)
    np.testing.assert_allclose(summary["reduction_vs_unplanned"], [1 - 0.5 / 0.8, 1 - 0.6 / 0.8, 1 - 0.65 / 1.2])
    merged, meta = reflex.load(out / reflex.REFLEX_FILE, scene)
    assert merged.triggers == ("time", "pitch", "pitch") and meta["sources"] == summary["sources"]
    np.testing.assert_allclose(np.asarray(merged.poses)[:, 0, 0], [0.1, 0.2, 0.2])
    assert (out / "config.json").is_file() and (out / "summary.json").is_file()
    # A run of 3 keyframes merges with one of 2: the shorter schedule repeats its last keyframe, 0 s after it.
    longer = reflex.Reflex(poses=np.full((3, 3, kin.lo.shape[0]), 0.3, np.float32), delays=np.full((3, 3), 0.05, np.float32),
                           triggers=("pitch",))
    reflex.save(tmp_path / "b" / reflex.REFLEX_FILE, scene, kin, longer)
    three = mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(tmp_path / "m3")))
    assert three["triggers"] == ["time", "pitch", "pitch"]
    padded, _ = reflex.load(tmp_path / "m3" / reflex.REFLEX_FILE, scene)
    np.testing.assert_allclose(np.asarray(padded.poses)[0], np.full((3, kin.lo.shape[0]), 0.1), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(padded.delays), [[0.0, 0.1, 0.0], [0.05] * 3, [0.05] * 3], rtol=1e-6)
    reflex.save(tmp_path / "b" / reflex.REFLEX_FILE, scene, kin, _table(scene, kin, 0.2, trigger="pitch"))
    # Without the head's weight, b's lower impulse wins the two-feet stance too.
    again = mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(tmp_path / "m0"),
                                          cost=FallCostConfig(tumble_penalty=1.0)))
    assert again["triggers"] == ["pitch", "pitch", "pitch"]
    with pytest.raises(ValueError, match="no head_contact figures"):  # the hand-made summaries have none
        mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(tmp_path / "h"),
                                      cost=FallCostConfig(tumble_penalty=1.0, head_weight=0.01, head_contact_weight=1.0)))
    with pytest.raises(ValueError, match="already holds a reflex"):
        mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(out)))
    write_config(rs.ReflexConfig(trigger="pitch", eval_falls=4, seed=7), tmp_path / "b" / "config.json")
    with pytest.raises(ValueError, match=r"not validated on the same falls: their \['seed'\] differ"):
        mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(tmp_path / "x")))
    (tmp_path / "b" / "summary.json").unlink()
    with pytest.raises(ValueError, match="has no summary.json"):
        mr.merge(mr.MergeReflexConfig(runs=(str(tmp_path / "a"), str(tmp_path / "b")), out=str(tmp_path / "x")))
    with pytest.raises(ValueError, match="runs must name at least two"):
        mr.MergeReflexConfig(runs=(str(tmp_path / "a"),), out=str(tmp_path / "x"))
