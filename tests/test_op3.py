"""The ROBOTIS OP3 folder: it loads, its MJCF matches the facts and its generator, MJX agrees with CPU MuJoCo on a
pushed fall, and a tiny training run on it finishes (docs/op3.md)."""

import importlib.util

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from fallmace.model.robot import ROBOTS_DIR, load_robot

FOLDER = ROBOTS_DIR / "op3"


@pytest.fixture(scope="module")
def op3():
    return load_robot("op3")


@pytest.fixture(scope="module")
def mj_model(op3):
    return op3.load_model()


def test_the_folder_loads(op3):
    assert op3.name == "op3" and op3.n_experts == 8
    assert op3.part_names == ("r_toe", "r_heel", "l_toe", "l_heel", "knees", "elbows", "hands", "head", "toes")
    assert [s.name for s in op3.stances] == ["two_feet", "unbalanced", "one_foot"]
    np.testing.assert_allclose(op3.forward, [1, 0, 0])
    assert op3.sampler.r_range == (0.05, 0.32) and op3.push_scale == pytest.approx(2 * op3.mass / 1.077, rel=1e-3)
    # The arms' groups mirror each other (opposite axes); the BioloidGP's axes are not mirrored.
    assert op3.sampler.joint_signs[:2] == ((1.0, -1.0), (1.0, -1.0))
    assert all(s == 1.0 for g in load_robot("bioloidgp").sampler.joint_signs for s in g)


def test_the_mjcf_matches_the_facts(mj_model, op3):
    m = mj_model
    assert m.nu == 20 and m.njnt == 21 and m.nbody == 22
    assert m.body_subtreemass[1] == pytest.approx(3.147, rel=0.01) and op3.mass == pytest.approx(3.147, rel=0.01)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    anchor = lambda j: d.xanchor[m.joint(j).id]  # noqa: E731
    for side in "lr":
        assert np.linalg.norm(anchor(f"{side}_hip_pitch") - anchor(f"{side}_knee")) == pytest.approx(0.110, abs=5e-4)
        assert np.linalg.norm(anchor(f"{side}_knee") - anchor(f"{side}_ank_pitch")) == pytest.approx(0.110, abs=5e-4)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], 21.1)
    np.testing.assert_allclose(m.actuator_forcerange, np.tile([-5.0, 5.0], (20, 1)))
    np.testing.assert_allclose(m.dof_damping[6:], 1.084)
    assert np.all(m.jnt_limited[1:]) and np.all(m.jnt_range[1:, 0] < m.jnt_range[1:, 1])
    # Knees bend one way: the left knee's flexion is positive, the right's negative (mirrored axes).
    assert m.joint("l_knee").range[0] == 0 and m.joint("r_knee").range[1] == 0


def test_primitive_geoms_touch_only_the_floor(mj_model):
    m = mj_model
    floor = m.geom("floor").id
    robot = [g for g in range(m.ngeom) if g != floor]
    kinds = {int(m.geom_type[g]) for g in robot}
    assert kinds <= {mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_SPHERE}
    for g in robot:  # never each other, always the floor
        assert not (m.geom_contype[g] & m.geom_conaffinity[robot]).any()
        assert m.geom_contype[g] & m.geom_conaffinity[floor] or m.geom_contype[floor] & m.geom_conaffinity[g]


def test_keyframes_stand_on_the_floor_and_the_servos_hold_two_feet(mj_model):
    m = mj_model
    d = mujoco.MjData(m)
    for k in range(m.nkey):
        mujoco.mj_resetDataKeyframe(m, d, k)
        mujoco.mj_forward(m, d)
        assert -5e-4 < d.contact.dist[: d.ncon].min() < 0, m.key(k).name
    mujoco.mj_resetDataKeyframe(m, d, 0)
    for _ in range(500):
        mujoco.mj_step(m, d)
    assert abs(d.qpos[2] - m.key_qpos[0, 2]) < 3e-3 and np.abs(d.actuator_force).max() < 5.0


def test_the_mjcf_is_the_build_scripts_output():
    module_spec = importlib.util.spec_from_file_location("op3_build_mjcf", FOLDER / "build_mjcf.py")
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    assert module.build() == (FOLDER / "op3.xml").read_text(), "op3.xml is stale: run robots/op3/build_mjcf.py"


def test_mirrored_groups_give_mirrored_arms(op3, mj_model):
    from fallmace.config import TableConfig
    from fallmace.model.feasibility import sample_poses

    d = mujoco.MjData(mj_model)
    left, right = mj_model.site("site_l_hand").id, mj_model.site("site_r_hand").id
    for qpos in sample_poses(op3, mj_model, TableConfig(n_samples=5)):
        d.qpos[:] = qpos
        mujoco.mj_kinematics(mj_model, d)
        np.testing.assert_allclose(d.site_xpos[left][[0, 2]], d.site_xpos[right][[0, 2]], atol=1e-6)


@pytest.mark.slow
def test_mjx_matches_cpu_mujoco_on_a_pushed_fall(mj_model, op3):
    """Unbalanced, pushed on the back with the BioloidGP's 5 N times push_scale for 0.1 s, 0.2 s of MJX (float32)
    against CPU MuJoCo (float64), the stance held: the two agree on the pose until the first impact."""
    import jax
    from mujoco import mjx

    m = mj_model
    key = m.key("unbalanced").id
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, key)
    mujoco.mj_forward(m, d)
    torso, site = m.body("body_link").id, m.site("site_push").id
    force = 5.0 * op3.push_scale * op3.forward
    mx, dx = mjx.put_model(m), mjx.put_data(m, d)
    steps = 200

    def wrench(site_pos, com):
        return jnp.zeros((m.nbody, 6)).at[torso].set(jnp.concatenate([force, jnp.cross(site_pos - com, force)]))

    @jax.jit
    def rollout(dx):
        def step(_, x):
            push = jnp.where(x.time < 0.1, 1.0, 0.0) * wrench(x.site_xpos[site], x.xipos[torso])
            return mjx.step(mx, x.replace(xfrc_applied=push))
        return jax.lax.fori_loop(0, steps, step, dx)

    dx = rollout(dx)
    for _ in range(steps):
        push = wrench(d.site_xpos[site], d.xipos[torso]) if d.time < 0.1 else np.zeros((m.nbody, 6))
        d.xfrc_applied[:] = np.asarray(push)
        mujoco.mj_step(m, d)
    assert d.qpos[2] < m.key_qpos[key, 2] - 0.02  # it is falling
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=5e-3)


@pytest.mark.slow
def test_a_quick_training_run_on_op3_finishes(tmp_path):
    import scale_jobs

    import train

    args = [*scale_jobs.TINY, "--robot", "op3", "--out-dir", str(tmp_path), "--run-name", "op3",
            "--cache-dir", str(tmp_path / "cache"), "--tables.n-samples", "500", "--dp.n-theta1", "8",
            "--dp.n-dtheta1", "8", "--dp.n-r1", "3", "--n-test", "10"]
    run_dir = train.main(train.parse_cli(args))
    assert (run_dir / "policy.npz").is_file() and (run_dir / "summary.json").is_file()
    from fallmace.experiment import load_run

    run = load_run(run_dir, str(tmp_path / "cache"))
    assert run.experiment.spec.name == "op3" and run.experiment.tables.config.r_max == 0.32
