"""The full-body side: projection, IK, the impulse metric, MJX against CPU MuJoCo, DP against Unplanned."""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from tiers import slow_fixture

from fallmace.body import contacts, falls, ik, reference
from fallmace.body.projection import project


def _rotation(axis, angle):
    q = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float), angle)
    return q


def test_scene_maps_geoms_to_parts(scene, spec):
    names = {mujoco.mj_id2name(scene.mj_model, mujoco.mjtObj.mjOBJ_GEOM, g): p for g, p in enumerate(scene.geom_part)}
    assert names["floor"] == -1
    assert names["c_r_toe"] == spec.part_index("r_toe") and names["c_head"] == spec.part_index("head")
    assert names["c_l_ankle"] == len(spec.parts)  # a collision geom of no part
    assert scene.mass == pytest.approx(spec.mass)


def test_projection_returns_the_pendulum_values(scene, spec):
    """A stance pose turned rigidly about its pivot to theta1 and spinning at dtheta1 about it projects back to them."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    stance = spec.stance_index("one_foot")
    pivot_part = spec.stances[stance].contact
    d.qpos[:] = scene.stance_qpos[stance]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    pivot = d.site_xpos[scene.part_sites[pivot_part]].mean(0)
    lateral = np.cross(scene.up, scene.forward)  # turning about it by +a tips the body forward
    rod = d.subtree_com[0] - pivot
    theta_now = np.arctan2(rod @ scene.forward, rod @ scene.up)
    theta1, dtheta1 = 0.4, 2.5
    q_turn = _rotation(lateral, theta1 - theta_now)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, q_turn)
    rot = rot.reshape(3, 3)
    root = d.qpos[:3] - pivot
    d.qpos[:3] = pivot + rot @ root
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, q_turn, scene.stance_qpos[stance][3:7])
    d.qpos[3:7] = quat
    omega = dtheta1 * lateral
    d.qvel[:] = 0.0
    d.qvel[:3] = np.cross(omega, d.qpos[:3] - pivot)
    body_rot = np.zeros(9)
    mujoco.mju_quat2Mat(body_rot, quat)
    d.qvel[3:6] = body_rot.reshape(3, 3).T @ omega  # the free joint's angular velocity is in the body frame
    from mujoco import mjx

    dx = jax.jit(mjx.forward)(scene.mjx_model, mjx.put_data(m, d))
    s = jax.jit(lambda x: project(scene, x, pivot_part))(dx)
    assert float(s.theta1) == pytest.approx(theta1, abs=1e-4)
    assert float(s.dtheta1) == pytest.approx(dtheta1, abs=1e-3)
    assert float(s.r1) == pytest.approx(spec.stances[stance].r1, abs=1e-4)
    assert float(s.dr1) == pytest.approx(0.0, abs=1e-4)
    assert int(s.c1) == pivot_part


def test_ik_reaches_reachable_targets_within_limits(scene, kin, spec):
    base = jnp.asarray(scene.stance_qpos[spec.stance_index("one_foot")])
    c1, c2 = spec.part_index("r_toe"), spec.part_index("hands")
    rng = np.random.default_rng(0)
    goals = jnp.asarray(rng.uniform(0.75 * kin.lo + 0.25 * kin.hi, 0.25 * kin.lo + 0.75 * kin.hi, (6, len(kin.lo))), jnp.float32)
    triples = jax.jit(jax.vmap(lambda z: ik.triple(scene, kin, base, z, c1, c2)))
    targets = triples(goals)
    # Six reachable targets and an unreachable one, solved in one batch.
    z, reached, e = jax.jit(jax.vmap(lambda t: ik.solve(scene, kin, base, c1, c2, t)))(
        jnp.concatenate([targets, jnp.asarray([[0.6, 0.02, 1.0]], jnp.float32)]))
    z, reached, e = np.asarray(z), np.asarray(reached), np.asarray(e)
    assert reached[:6].all(), e[:6]
    got = triples(jnp.asarray(z[:6]))
    np.testing.assert_array_less(np.abs(np.asarray(got - targets))[:, :2], ik.TOLERANCE[0])
    assert (z >= kin.lo - 1e-6).all() and (z <= kin.hi + 1e-6).all()  # all seven inside the limits
    # Unreachable: the closest pose, flagged, finite.
    assert not reached[6] and np.isfinite(z[6]).all() and np.isfinite(e[6]).all()


def test_impulse_metric_on_a_synthetic_force_trace():
    dt, m, g = 0.001, 1.0, 9.81
    trace = np.full(200, m * g)  # standing: no impulse
    trace[50:55] = m * g + 40.0  # a 5 ms pulse: 0.2 N s
    trace[60:70] = m * g + 10.0  # 10 ms later, within 20 ms of the first: 0.1 N s more
    trace[150:152] = m * g + 100.0  # alone: 0.2 N s
    trace[180:190] = 0.0  # airborne: never negative
    meter = contacts.meter_init(0, dt)
    for f in trace:
        meter = contacts.meter_update(meter, jnp.asarray([f], jnp.float32), m, g, dt)
    assert float(meter.max_window) == pytest.approx(0.3, rel=1e-4)
    ref = contacts.windowed_impulse(trace, m, g, dt)
    assert ref.max() == pytest.approx(0.3, rel=1e-9) and ref[151] == pytest.approx(0.2, rel=1e-9)
    assert float(meter.max_part_window[0]) == pytest.approx(0.3, rel=1e-4)


@slow_fixture(scope="module")
def one_foot_push(scene, spec):
    stance = jnp.asarray([spec.stance_index("one_foot")])
    sims, s0 = falls.push_phase(scene, stance, jnp.asarray([6.0]))
    return stance, sims, s0


def test_mjx_matches_cpu_mujoco_on_a_pushed_fall(scene, spec, one_foot_push):
    """One-foot 6 N, Unplanned: the same contacts (set and first two in order up to 5 ms), max impulse within 15%.

    The two agree to 1e-5 in qpos for the first 30 ms; balanced on one 5 mm toe capsule the pose then amplifies
    float32 rounding (MJX) against float64 (CPU MuJoCo) to a few mm by the push's end, and the stiff impacts
    amplify it further, which is why the tolerances are loose."""
    stance, sims, _ = one_foot_push
    un, _ = falls.unplanned_falls(scene, sims, duration_s=1.0)
    ref = reference.cpu_fall(scene, int(stance[0]), 6.0, duration_s=1.0)
    mjx_touch, cpu_touch = np.asarray(un.first_touch[0]), ref["first_touch"]
    np.testing.assert_array_equal(np.isfinite(mjx_touch), np.isfinite(cpu_touch))
    both = np.isfinite(cpu_touch)
    np.testing.assert_allclose(mjx_touch[both], cpu_touch[both], atol=0.03)
    assert float(un.max_window_impulse[0]) == pytest.approx(ref["max_window_impulse"], rel=0.15)
    # Before the first impact the two simulations stay close.
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = scene.stance_qpos[int(stance[0])]
    d.ctrl[:] = scene.stance_ctrl[int(stance[0])]
    mujoco.mj_forward(m, d)
    for _ in range(100):
        reference.push_cpu(scene, d, 6.0)
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(np.asarray(sims.data.qpos[0]), d.qpos, atol=1e-2)


def test_dp_controller_beats_unplanned_on_one_foot_6n(scene, kin, table_cache, one_foot_push):
    from fallmace.config import DPConfig, RunConfig, TrainConfig
    from fallmace.experiment import build_experiment

    stance, sims, s0 = one_foot_push
    dp_config = DPConfig(n_rdot=5, n_theta2=11, n_theta1=32, n_dtheta1=31, n_r1=5)
    planner = build_experiment(TrainConfig(dp=dp_config, run=RunConfig(cache_dir=str(table_cache)))).planner
    un, _ = falls.unplanned_falls(scene, sims, duration_s=1.0)
    (dp, _), plans = falls.dp_falls(scene, kin, planner, sims, s0, duration_s=1.0)
    assert (plans.parts[:, 0] >= 0).sum() >= 1  # time-major (K, B): the one fall's planned contacts
    assert float(dp.max_window_impulse[0]) < float(un.max_window_impulse[0])


def test_full_body_tables_from_synthetic_falls():
    """The contact-sequence text, the sweep's means and reductions and the report, on hand-made falls."""
    from fallmace.evaluation import full_body as evaluate
    from fallmace.evaluation import full_body_report as outputs

    names = ("r_toe", "hands", "head")
    inf = np.inf
    s = falls.FallSummary(max_window_impulse=np.array([0.8]), part_window_impulse=np.array([[0.1, 0.6, 0.8, 0.0]]),
                          first_touch=np.array([[inf, 0.3, 0.5, 0.2]]), touching0=np.array([[True, False, False, False]]),
                          peak_accel_g=np.array([5.0]), max_torso_pitch=np.array([1.9]),
                          max_torso_tilt=np.array([1.9]))
    assert not s.tumbled[0]
    assert evaluate.sequence_text(names, s, 0) == "hands 0.60 > head 0.80"  # the last bucket (no part) is left out
    rows = [{"stance": st, "controller": c, "max_impulse": j, "head_peak_g": g, "push_N": 3.0, "contacts": "hands 0.50",
             "head_contact": c == "unplanned" or st == "b"}
            for st, c, j, g in (("a", "unplanned", 1.0, 6.0), ("a", "dp", 0.5, 4.0), ("a", "policy", 0.4, 3.0),
                                ("b", "unplanned", 2.0, 8.0), ("b", "dp", 1.0, 5.0), ("b", "policy", 1.6, 4.0))]
    summary = evaluate.sweep_summary(rows)
    assert summary["all"]["head_contacts"] == {"unplanned": 2, "dp": 1, "policy": 1}
    assert summary["a"]["policy_reduction_vs_unplanned"] == pytest.approx(0.6)
    assert summary["all"]["mean_max_impulse"]["policy"] == pytest.approx(1.0)
    assert summary["all"]["policy_reduction_vs_unplanned"] == pytest.approx(1 - 1.0 / 1.5)
    table = [r | {"paper_max_impulse": 0.5, "theta1_0": 0.1, "dtheta1_0": 2.0, "r1_0": 0.18} for r in rows[:3]]
    md = outputs.markdown({"table1": table, "sweep": summary, "n_falls": 6, "pushes_N": [3.0],
                           "push_mapping": [{"stance": "a", "push_N": 3.0, "theta1": 0.1, "dtheta1": 2.0, "r1": 0.18}]})
    assert "| a | 3 | policy | hands 0.50 | 0.400 | 0.50 | 3.0 |" in md and "-60%" in md
    assert "| 6.0 / 4.0 / 3.0 | 0 / 0 / 0 | 1 / 0 / 0 |" in md  # stance a: the falls on the head part


def test_direction_table_bins_pushes_by_sector(tmp_path):
    """Falls binned into 45° sectors by push direction (the wrap at 180° included), per controller, with the table
    and the polar plot."""
    from fallmace.evaluation import full_body as evaluate
    from fallmace.evaluation import full_body_report as outputs
    from fallmace.infra import plots

    falls_ = [(10.0, 1.0, 0.5), (-20.0, 2.0, 1.0), (22.5, 3.0, 3.0), (179.0, 4.0, 2.0), (-170.0, 6.0, 1.0)]
    rows = [{"controller": c, "push_angle_deg": a, "max_impulse": j, "head_peak_g": 10 * j, "tumbled": c == "joint" and a > 170}
            for a, ju, jj in falls_ for c, j in (("unplanned", ju), ("joint", jj))]
    d = {e["direction_deg"]: e for e in evaluate.direction_summary(rows)}
    assert sorted(d) == [-180.0, 0.0, 45.0]  # 22.5° opens the 45° sector; 179° and -170° share the back one
    assert d[0.0]["n_falls"] == 2 and d[0.0]["mean_max_impulse"] == {"unplanned": 1.5, "joint": 0.75}
    assert d[-180.0]["mean_max_impulse"]["unplanned"] == pytest.approx(5.0) and d[-180.0]["tumbles"]["joint"] == 1
    lines = outputs.direction_table(list(d.values()), ["unplanned", "joint"])
    assert "| -180 | 2 | 5.000 [0] | 1.500 (-70%) [1] |" in lines
    plots.direction_plot(tmp_path / "d.png", list(d.values()), {"unplanned": "Unplanned", "joint": "PPO"})
    assert (tmp_path / "d.png").stat().st_size > 1000


def test_contact_sectors_count_the_first_and_second_landings_beyond_the_feet():
    """Per sector and controller: the feet are skipped, the two most common first and second landings with their
    shares (a fall with one landing has "none" second), and the falls whose head part touched."""
    from fallmace.evaluation import full_body as evaluate
    from fallmace.evaluation import full_body_report as outputs

    seqs = [(5.0, "l_toe 0.10 > hands 0.40", False), (-10.0, "hands 0.30 > elbows 0.20", False),
            (15.0, "r_heel 0.05 > l_heel 0.02 > hands 0.50", False), (170.0, "r_heel 0.10 > head 0.90 > elbows 0.10", True)]
    rows = [{"controller": "joint", "push_angle_deg": a, "contacts": c, "head_contact": h} for a, c, h in seqs]
    assert evaluate.landings(seqs[3][1], ["l_toe", "r_heel"]) == ["head", "elbows"]
    got = {e["direction_deg"]: e for e in evaluate.contact_sectors(rows, ["l_toe", "l_heel", "r_heel"])}
    assert sorted(got) == [-180.0, 0.0]
    front = got[0.0]
    assert front["n_falls"] == 3 and front["first"]["joint"] == [["hands", 1.0]]
    assert front["second"]["joint"] == [["none", pytest.approx(2 / 3)], ["elbows", pytest.approx(1 / 3)]]
    assert got[-180.0]["first"]["joint"] == [["head", 1.0]] and got[-180.0]["head_contacts"]["joint"] == 1
    lines = outputs.contact_sector_table(list(got.values()), ["joint"])
    assert "| 0 | PPO (joint space) | hands 100% | none 67%, elbows 33% | 0/3 |" in lines


def test_direction_falls_pick_the_strongest_push_of_each_direction():
    """The traced falls: per 45° direction, the strongest push within 22.5° of it (270° also written -90°); a
    direction without a push near it gives none; each is filmed side-on to its push."""
    from fallmace.evaluation import full_body_report as outputs

    angle = np.radians([0.0, 80.0, 100.0, 120.0, -95.0, 250.0, 180.0, 10.0])
    push = np.asarray([8.0, 3.0, 5.0, 7.9, 2.0, 6.0, 7.0, 8.5])
    assert outputs.direction_falls(angle, push) == [(7, "forward 8N"), (2, "left 5N"), (3, "back_left 8N"),
                                                     (6, "back 7N"), (5, "right 6N")]
    assert outputs.direction_falls(np.radians([200.0]), np.asarray([1.0])) == [(0, "back 1N")]
    scene = types.SimpleNamespace(forward=(0.0, -1.0, 0.0), up=(0.0, 0.0, 1.0))
    np.testing.assert_allclose(outputs.fall_direction(scene, np.pi / 2), [1.0, 0.0, 0.0], atol=1e-12)  # up x forward


def test_fall_detection_is_the_energy_test():
    """The policy engages only when the pendulum passes the vertical: dtheta1^2 > 2 g (1 - cos theta1) / r1."""
    from fallmace.body.controllers import is_falling
    from fallmace.model.abstract import FallState

    th, r = -0.118, 0.181
    g = 9.8  # the abstract model's g
    w_min = np.sqrt(2 * g * (1 - np.cos(th)) / r)
    z = np.zeros(5, np.float32)
    s = FallState(c1=z.astype(np.int32), theta1=np.array([th, th, 0.1, 0.1, th], np.float32),
                  dtheta1=np.array([0.99 * w_min, 1.01 * w_min, 0.01, -0.5, -3.0], np.float32), r1=z + r, dr1=z, t=z)
    np.testing.assert_array_equal(np.asarray(is_falling(s, g)), [False, True, True, False, False])


def test_traces_file_and_the_filmstrip_command(tmp_path, scene):
    """traces_2017.npz round-trips; the renderer refuses a directory without traces or without GL, and renders
    one PNG per case and controller where GL works."""
    from fallmace.body import pictures
    from fallmace.evaluation import full_body_report as outputs

    T, nq = 30, scene.mj_model.nq
    qpos = np.repeat(np.asarray(scene.stance_qpos)[:, None], T, 1)  # (3 stances, T, nq): standing still
    times = np.repeat(np.linspace(0.0, 0.29, T)[None], 3, 0)
    outputs.write_traces(tmp_path / outputs.TRACES, ["a 1N", "b 2N", "c 3N"], {"dp": {"qpos": qpos, "time": times}}, "bioloidgp")
    with np.load(tmp_path / outputs.TRACES) as z:
        assert (list(z["cases"]) == ["a 1N", "b 2N", "c 3N"] and z["dp_qpos"].shape == (3, T, nq)
                and str(z["robot"]) == "bioloidgp")
    with pytest.raises(SystemExit, match="no traces_2017.npz"):
        outputs.main([str(tmp_path / "elsewhere")])
    ok, why = pictures.gl_available()
    if not ok:
        with pytest.raises(SystemExit, match="cannot render"):
            outputs.main([str(tmp_path)])
        return
    outputs.main([str(tmp_path)])
    assert sorted(p.name for p in tmp_path.glob("filmstrip_*.png")) == ["filmstrip_a_1N_dp.png", "filmstrip_b_2N_dp.png",
                                                                        "filmstrip_c_3N_dp.png"]


def test_tumble_detector_on_a_fall_over_the_head_and_one_that_stops_on_the_hands(scene):
    """The torso's pitch from MJX poses (rotations about the robot's lateral axis, forward positive), unwrapped step
    by step: a fall that rotates on over the head (to lying on the back, 270 deg) tumbles; one that stops face down
    on the hands (110 deg) does not."""
    from mujoco import mjx

    from fallmace.body import rollout

    def pitch_of(angle):  # the stance pose with the torso turned by ``angle`` about +x (forward is -y)
        qpos = jnp.asarray(scene.stance_qpos[0]).at[3:7].set(jnp.asarray([jnp.cos(angle / 2), jnp.sin(angle / 2), 0.0, 0.0]))
        d = mjx.forward(scene.mjx_model, mjx.make_data(scene.mjx_model).replace(qpos=qpos))
        return rollout.torso_pitch(scene, d)

    pitches = jax.jit(jax.vmap(pitch_of))
    np.testing.assert_allclose(np.asarray(pitches(jnp.asarray([0.0, 0.5, -0.3]))), [0.0, 0.5, -0.3], atol=1e-5)

    def max_unwrapped(angles):
        raw = np.asarray(pitches(jnp.asarray(angles, jnp.float32)))
        unwrapped = [raw[0]]
        for r in raw[1:]:
            unwrapped.append(float(rollout.unwrap_step(unwrapped[-1], r)))
        return max(unwrapped), unwrapped[-1]

    over, end = max_unwrapped(np.linspace(0.0, np.radians(270), 60))  # wrapped, 270 deg reads as -90 deg
    assert end == pytest.approx(np.radians(270), abs=1e-4) and rollout.tumbled(over)
    hands, _ = max_unwrapped(np.concatenate([np.linspace(0.0, np.radians(110), 40), np.linspace(np.radians(110), 1.6, 10)]))
    assert hands == pytest.approx(np.radians(110), abs=1e-4) and not rollout.tumbled(hands)
