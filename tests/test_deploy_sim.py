"""The CPU deployment loop (``fallmace.sim``): Unplanned against the CPU MuJoCo reference, its observation against
the environment's, the joint policy against MJX's controller on the same falls, the sim-to-sim table, the command
and its refusals, and a video rendered headless."""

import json

import mujoco
import numpy as np
import pytest

from fallmace.model.robot import load_robot
from fallmace.sim import compare
from fallmace.sim.loop import CpuRobot, JointPolicyController, Sensors, Unplanned, push_wrench, run_fall
from fallmace.sim.robot import push_direction

CASES = ((0, 3.0), (1, 5.0), (2, 6.0))
"""The 2017 cases (stance index, push N)."""


@pytest.fixture(scope="module")
def robot():
    return CpuRobot(load_robot("bioloidgp"))


def test_unplanned_in_the_loop_is_the_cpu_reference(robot):
    """The loop's Unplanned falls are ``reference.cpu_fall``'s (the CPU twin MJX is tested against), figure for
    figure; the feet are the environment's."""
    from fallmace.body import reference
    from fallmace.body.scene import make_scene
    from fallmace.rl.env import feet_parts

    scene = make_scene(robot.spec)
    np.testing.assert_array_equal(robot.feet, feet_parts(scene))
    for stance, push in CASES:
        ours = run_fall(robot, Unplanned(), robot.sweep_start(stance, push), 1.5)
        ref = reference.cpu_fall(scene, stance, push, 0.1, 1.5)
        assert ours["max_impulse"] == pytest.approx(ref["max_window_impulse"], rel=1e-12)
        assert ours["head_peak_g"] == pytest.approx(ref["peak_accel_g"], rel=1e-12)
        np.testing.assert_array_equal(ours["first_touch"], ref["first_touch"])
        np.testing.assert_allclose(ours["part_window_impulse"], ref["part_window_impulse"], rtol=1e-9, atol=1e-12)
    assert ours["head_contact"] and ours["contacts"].endswith("head 1.05")  # Unplanned's one-foot fall lands the head


def test_the_loops_observation_is_the_environments(robot):
    """Mid-fall (unbalanced, 5 N, 0.3 s), the loop's observation from CPU MuJoCo equals ``rl.env.observe``'s pieces
    computed by MJX's kinematics on the same state: the projected abstract state and the IMU's gravity."""
    from mujoco import mjx

    from fallmace.body.projection import project
    from fallmace.body.scene import make_scene

    scene = make_scene(robot.spec)
    s = robot.sweep_start(1, 5.0)
    m, d = robot.model, mujoco.MjData(robot.model)
    d.qpos[:], d.ctrl[:] = s.qpos, s.ctrl
    mujoco.mj_forward(m, d)
    sensors = Sensors(robot, m, d, 1, s.ctrl)
    direction = push_direction(robot.ix.forward, robot.ix.up, 0.0)
    for _ in range(300):
        d.xfrc_applied[:] = 0.0
        if d.time < 0.1:
            d.xfrc_applied[robot.ix.push_body] = push_wrench(robot, d, 5.0, np.zeros(3), direction)
        mujoco.mj_step(m, d)
        sensors.update()
    obs = sensors.observe()
    assert sensors.contact == robot.spec.part_index("hands")
    st = project(scene, mjx.put_data(m, d), sensors.contact)
    np.testing.assert_allclose(obs[-4:], [float(st.theta1), 0.1 * float(st.dtheta1), 5 * float(st.r1), float(st.dr1)],
                               rtol=1e-5, atol=1e-6)
    nu = m.nu
    np.testing.assert_allclose(obs[2 * nu: 2 * nu + 3], d.xmat[robot.ix.torso_body].reshape(3, 3).T @ [0, 0, -1])
    np.testing.assert_allclose(obs[:nu], d.qpos[robot.act_qadr] - s.ctrl)
    assert obs[2 * nu + 9 + len(robot.feet)] == pytest.approx(0.3)  # the time since the push began


@pytest.mark.slow
def test_the_shipped_policy_in_the_loop_agrees_with_mjx_on_the_2017_cases(robot):
    """The shipped forward policy with its guards, in the CPU loop (float64) and in MJX's controller (float32, the
    evaluation's), on the 2017 cases: each max impulse within 15%, the same outcome class (no tumble, no head)."""
    import math

    from fallmace.body import falls
    from fallmace.body.scene import make_scene
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.rl.controller import joint_policy_falls, load_inputs

    scene = make_scene(robot.spec)
    path = robot.spec.folder / "joint_policy.npz"
    inputs = load_inputs(path, scene, guards=True, onset_tilt=math.radians(5.0))
    sims, _ = falls.push_phase(scene, np.asarray([c[0] for c in CASES]), np.asarray([c[1] for c in CASES], np.float32))
    mjx_falls, _ = joint_policy_falls(scene, sims, inputs, duration_s=1.5)
    ctrl = JointPolicyController(JointPolicy.load(path))
    head = robot.spec.part_index("head")
    for i, (stance, push) in enumerate(CASES):
        cpu = run_fall(robot, ctrl, robot.sweep_start(stance, push), 1.5)
        assert cpu["max_impulse"] == pytest.approx(float(mjx_falls.max_window_impulse[i]), rel=0.15)
        assert not cpu["tumbled"] and not cpu["head_contact"]
        assert not np.isfinite(np.asarray(mjx_falls.first_touch)[i, head])
        assert len(cpu["query_s"]) == 70  # 1.4 s at 50 Hz from the first query on


def test_sim2sim_counts_changed_outcomes():
    cpu = [{"max_impulse": 0.5, "tumbled": False, "head_contact": True, "head_peak_g": 8.0, "contacts": "a"},
           {"max_impulse": 0.3, "tumbled": False, "head_contact": False, "head_peak_g": 6.0, "contacts": "b"}]
    mjx = [{"max_impulse": "0.4", "tumbled": "False", "head_contact": "False", "head_peak_g": "7.0", "contacts": "a"},
           {"max_impulse": "0.3", "tumbled": "False", "head_contact": "False", "head_peak_g": "6.0", "contacts": "b"}]
    c = compare.sim2sim(cpu, mjx)
    assert c["same_outcome"] == 0.5 and c["new_in_cpu"] == {"tumbled": 0, "head_contact": 1}
    assert c["mean_rel_diff"] == pytest.approx(0.8 / 0.7 - 1.0) and c["worst"][0]["index"] == 0
    with pytest.raises(ValueError, match="not the same set"):
        compare.sim2sim(cpu, mjx[:1])


def test_deploy_sim_runs_the_shipped_policy_and_refuses_bad_input_by_name(tmp_path, capsys):
    """Two sweep falls through the command, with sensor noise and an action delay: its files and figures; a policy
    that is not there, starts that are not an evaluation and a bad field are refused in one line each."""
    from fallmace.apps.deploy_sim import cli, main
    from fallmace.sim.config import DeploySimConfig

    summary = main(DeploySimConfig(limit=2, obs_noise=0.02, delay_s=0.01, out=str(tmp_path / "d")))
    written = json.loads((tmp_path / "d" / "deploy_sim.json").read_text())
    assert written["n_falls"] == 2 == summary["n_falls"] and written["latency"]["n"] > 0
    assert (tmp_path / "d" / "deploy_falls.csv").read_text().count("\n") == 3
    for args, what in ((["--policy", str(tmp_path / "none.npz")], "no joint-policy export"),
                       (["--starts", str(tmp_path)], "not 'sweep' nor an evaluation directory"),
                       (["--obs-noise", "-1"], "DeploySimConfig.obs_noise must be in")):
        with pytest.raises(SystemExit) as e:
            cli(args + ["--out", str(tmp_path / "x")])
        captured = capsys.readouterr()
        assert what in " ".join((str(e.value) + captured.out + captured.err).replace("│", " ").split()), args


def test_a_fall_renders_to_a_video_headless(robot, tmp_path):
    from fallmace.body.pictures import gl_available
    from fallmace.sim.video import write_video

    ok, why = gl_available()
    if not ok:
        pytest.skip(why)
    r = run_fall(robot, Unplanned(), robot.sweep_start(0, 3.0), 0.3, trace=True)
    path = write_video(tmp_path / "fall", robot.model, r["qpos"], r["time"], robot.ix.forward, fps=10, slowdown=1.0,
                       size=(64, 48))
    assert path.suffix in (".mp4", ".gif") and path.stat().st_size > 1000


def test_traced_falls_render_to_side_by_side_videos(robot, tmp_path):
    """``fallmace filmstrips DIR --video``'s renderer: one video per traced fall, its controllers side by side."""
    import types

    from fallmace.body.pictures import gl_available
    from fallmace.evaluation.full_body_report import TRACES_DIRECTIONS, render_videos, write_traces

    ok, why = gl_available()
    if not ok:
        pytest.skip(why)
    falls = [run_fall(robot, Unplanned(), robot.sweep_start(st, 3.0), 0.2, trace=True) for st in (0, 1)]
    traces = {c: {"qpos": np.stack([f["qpos"] for f in falls]), "time": np.stack([f["time"] for f in falls])}
              for c in ("unplanned", "joint")}
    write_traces(tmp_path / TRACES_DIRECTIONS, ["forward 3N", "left 3N"], traces, "bioloidgp", angles=[0.0, np.pi / 2])
    scene = types.SimpleNamespace(spec=robot.spec, mj_model=robot.model, forward=robot.ix.forward, up=robot.ix.up)
    names = render_videos(tmp_path, scene, size=(48, 40))
    assert [n.rsplit(".", 1)[0] for n in names] == ["video_forward_3N", "video_left_3N"]
    from PIL import Image

    if names[0].endswith(".gif"):
        assert Image.open(tmp_path / names[0]).size == (96, 40)  # two panels side by side


def test_the_loop_runs_an_op3_export_at_its_control_rate(tmp_path):
    """The OP3 (no shipped joint policy yet): Unplanned in the loop is its CPU reference, and a fresh export of
    ``fallmace ppo --robot op3`` at 125 Hz (the OP3 framework's 8 ms cycle; its initial policy, which holds the pose)
    is queried every 8 ms from the push phase's end."""
    import dataclasses

    import jax

    from fallmace.body import reference
    from fallmace.body.scene import make_scene
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.rl import jaxppo
    from fallmace.rl.config import PPO_PRESETS, EnvConfig
    from fallmace.rl.env import FallEnv
    from fallmace.rl.training import export

    spec = load_robot("op3")
    scene = make_scene(spec)
    robot = CpuRobot(spec)
    push = 3.0 * spec.push_scale
    ours = run_fall(robot, Unplanned(), robot.sweep_start(0, push), 1.0)
    ref = reference.cpu_fall(scene, 0, push, 0.1, 1.0)
    assert ours["max_impulse"] == pytest.approx(ref["max_window_impulse"], rel=1e-12)
    cfg = dataclasses.replace(PPO_PRESETS["quick"][1], robot="op3", env=EnvConfig(control_hz=125.0))
    env = FallEnv(scene, cfg.env)
    export(tmp_path / "op3.npz", env, jaxppo.export_params(jaxppo.init_state(env, cfg, jax.random.PRNGKey(0))))
    policy = JointPolicy.load(tmp_path / "op3.npz")
    assert policy.control_dt == pytest.approx(0.008) and policy.meta["robot"] == "op3"
    r = run_fall(robot, JointPolicyController(policy, guards=False), robot.sweep_start(0, push), 0.5)
    assert len(r["query_s"]) == 50  # 0.4 s at 125 Hz
    held = run_fall(robot, Unplanned(), robot.sweep_start(0, push), 0.5)
    assert r["max_tilt"] == pytest.approx(held["max_tilt"], rel=0.2)  # the initial policy about holds the pose


@pytest.mark.slow
def test_an_evaluations_perturbed_falls_replay_in_the_loop_and_compare(robot, tmp_path):
    """Two randomised falls on perturbed robots (``random_falls.npz``'s fields, as an evaluation writes them): the
    loop's Unplanned is ``reference.cpu_fall`` on the same perturbed robot; ``--starts EVAL_DIR`` replays them and,
    against a table of the same figures, reports no difference and the same outcomes."""
    import csv

    import jax

    from fallmace.apps.deploy_sim import main
    from fallmace.body import falls, reference
    from fallmace.body.scene import make_scene
    from fallmace.config import ROBUST_DYNAMICS, RandomFallsConfig
    from fallmace.sim.config import DeploySimConfig
    from fallmace.sim.loop import starts_from_file

    scene = make_scene(robot.spec)
    cfg = RandomFallsConfig()  # forward pushes: reference.cpu_fall pushes along the forward axis
    start = jax.tree.map(np.asarray, falls.random_starts(scene, jax.random.PRNGKey(5), 2, cfg, None, ROBUST_DYNAMICS))
    fields = {f: getattr(start, f) for f in ("stance", "push", "push_s", "push_offset", "push_angle", "qpos", "ctrl")}
    fields |= {f"dyn_{f}": getattr(start.dyn, f) for f in ("body_mass", "body_inertia", "body_ipos", "geom_friction",
                                                             "actuator_gainprm", "actuator_biasprm", "dof_damping",
                                                             "dof_armature", "mass", "delay", "sent", "k")}
    ev = tmp_path / "eval"
    ev.mkdir()
    np.savez(ev / "random_falls.npz", seed=np.asarray(5), **fields)
    starts = starts_from_file(dict(np.load(ev / "random_falls.npz")))
    one = jax.tree.map(lambda x: x[0], start.dyn)
    ours = run_fall(robot, Unplanned(), starts[0], 1.0, hold_s=0.0)
    ref = reference.cpu_fall(scene, int(start.stance[0]), float(start.push[0]), float(start.push_s[0]), 1.0,
                             qpos=start.qpos[0], ctrl=start.ctrl[0], push_offset=start.push_offset[0], dyn=one)
    assert ours["max_impulse"] == pytest.approx(ref["max_window_impulse"], rel=1e-9)
    np.testing.assert_array_equal(ours["first_touch"], ref["first_touch"])
    plain = run_fall(robot, Unplanned(), dataclasses_replace(starts[0], model=None, mass=None), 1.0, hold_s=0.0)
    assert ours["max_impulse"] != pytest.approx(plain["max_impulse"], rel=1e-6)  # the perturbation is applied
    (ev / "full_body.json").write_text('{"duration_s": 1.0, "random": {"config": {"push_s_max": 0.15}}}')
    first = main(DeploySimConfig(policy="unplanned", starts=str(ev), compare=False, out=str(tmp_path / "a")))
    with open(tmp_path / "a" / "deploy_falls.csv") as f, open(ev / "random_falls.csv", "w", newline="") as g:
        rows = list(csv.DictReader(f))
        w = csv.DictWriter(g, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    again = main(DeploySimConfig(policy="unplanned", starts=str(ev), out=str(tmp_path / "b")))
    assert again["sim2sim"]["same_outcome"] == 1.0 and abs(again["sim2sim"]["mean_rel_diff"]) < 1e-12
    assert again["mean_max_impulse"] == first["mean_max_impulse"] and again["duration_s"] == 1.0


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)
