"""The BioloidGP MJCF: loads in MuJoCo and MJX, matches the URDF, and MJX agrees with CPU MuJoCo."""


import mujoco
import numpy as np
import pytest

from fallmace.model.robot import ROBOTS_DIR

MJCF = ROBOTS_DIR / "bioloidgp" / "bioloidgp.xml"


@pytest.fixture(scope="module")
def mj_model():
    return mujoco.MjModel.from_xml_path(str(MJCF))


def test_structure(mj_model):
    m = mj_model
    assert m.nu == 16 and m.njnt == 17 and m.nq == 23 and m.nv == 22
    assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    np.testing.assert_allclose(m.jnt_range[1:], np.tile([-2.618, 2.618], (16, 1)))
    np.testing.assert_allclose(m.dof_damping[6:], 0.15)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], 60.0)
    np.testing.assert_allclose(m.actuator_biasprm[:, :3], np.tile([0.0, -60.0, -1.0], (16, 1)))
    np.testing.assert_allclose(m.actuator_forcerange, np.tile([-0.75, 0.75], (16, 1)))
    assert [m.key(i).name for i in range(m.nkey)] == ["two_feet", "unbalanced", "one_foot"]


def test_mass_and_height_match_the_urdf(mj_model, spec):
    # URDF link masses sum to 1.07701 kg; the mesh bounding box is 0.3404 m tall.
    assert mj_model.body_subtreemass[1] == pytest.approx(1.07701, abs=1e-5)
    assert spec.mass == pytest.approx(1.07701, abs=1e-5)
    assert spec.height == pytest.approx(0.3404, abs=0.002)


def test_only_robot_floor_contacts(mj_model):
    m = mj_model
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    colliders = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    for a in colliders:
        for b in colliders:
            if a < b:
                can = (m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a])
                assert bool(can) == (floor in (a, b)), (m.geom(a).name, m.geom(b).name)
    prims = {int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_SPHERE)}
    assert all(int(m.geom_type[g]) in prims for g in colliders if g != floor)


def test_keyframes_stand_on_the_floor(mj_model):
    d = mujoco.MjData(mj_model)
    for k in range(mj_model.nkey):
        mujoco.mj_resetDataKeyframe(mj_model, d, k)
        mujoco.mj_forward(mj_model, d)
        assert d.ncon > 0, mj_model.key(k).name
        assert -5e-4 < d.contact.dist[: d.ncon].min() < 0  # the build script settles 0.3 mm in


def test_mjcf_is_the_build_scripts_output():
    import importlib.util

    path = ROBOTS_DIR / "bioloidgp" / "build_mjcf.py"
    module_spec = importlib.util.spec_from_file_location("build_mjcf", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    assert module.build() == MJCF.read_text(), "bioloidgp.xml is stale: run robots/bioloidgp/build_mjcf.py"


def test_mjx_matches_cpu_on_a_standing_rollout(mj_model):
    import jax
    from mujoco import mjx

    d = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, d, 0)
    mx = mjx.put_model(mj_model)
    dx = mjx.put_data(mj_model, d)
    steps = 100

    @jax.jit
    def rollout(dx):
        return jax.lax.fori_loop(0, steps, lambda _, x: mjx.step(mx, x), dx)

    dx = rollout(dx)
    for _ in range(steps):
        mujoco.mj_step(mj_model, d)
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=2e-4)
    assert abs(d.qpos[2] - mj_model.key_qpos[0, 2]) < 2e-3  # it stands
