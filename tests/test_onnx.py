"""The ONNX export of the joint-space policies: parity with the numpy policy on 10,000 random observations, a
symbolic batch, the meta carried in the graph, and the deployment loop on either backend."""

import pathlib

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from fallmace.deploy.joint_policy import GuardedJointPolicy, JointPolicy  # noqa: E402
from fallmace.deploy.onnx_export import OnnxJointPolicy, onnx_model, write_onnx  # noqa: E402

FOLDER = pathlib.Path(__file__).parents[1] / "fallmace/robots/bioloidgp"


@pytest.mark.parametrize("name", ["joint_policy.npz", "joint_policy_any.npz"])
def test_the_graph_is_the_numpy_policy_on_random_observations(name, tmp_path):
    policy = JointPolicy.load(FOLDER / name)
    graph = OnnxJointPolicy(write_onnx(policy, tmp_path / "p.onnx"))
    rng = np.random.default_rng(1)
    obs = policy.mean + 2.0 * policy.std * rng.standard_normal((10_000, policy.observation_size))
    start = rng.uniform(policy.ctrl_lo, policy.ctrl_hi, (10_000, policy.action_size))
    np.testing.assert_allclose(graph.targets(obs, start), policy.targets(obs, start), atol=1e-5, rtol=0)
    np.testing.assert_allclose(graph.action(obs[:7]), policy.action(obs[:7]), atol=1e-5, rtol=0)
    assert graph.targets(obs[0], start[0]).shape == (policy.action_size,)  # batch 1, unbatched in and out
    assert graph.meta == policy.meta and graph.control_dt == policy.control_dt
    model = onnx_model(policy)
    assert [i.name for i in model.graph.input] == ["observation", "start_targets"]
    assert [o.name for o in model.graph.output] == ["targets", "action"]
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"
    guarded = GuardedJointPolicy(graph, start[0], [0.0, 0.0, -1.0])  # the guards run on top of the graph
    assert guarded.targets(obs[0], 0.1).shape == (policy.action_size,)
    with pytest.raises(ValueError, match="obs must have"):
        graph.targets(obs[0, :5], start[0])


def test_the_loop_runs_the_graph_as_it_runs_the_numpy_policy(tmp_path):
    from fallmace.model.robot import load_robot
    from fallmace.sim.loop import CpuRobot, JointPolicyController, run_fall

    robot = CpuRobot(load_robot("bioloidgp"))
    policy = JointPolicy.load(FOLDER / "joint_policy.npz")
    graph = OnnxJointPolicy(write_onnx(policy, tmp_path / "p.onnx"))
    start = robot.sweep_start(1, 5.0)
    a = run_fall(robot, JointPolicyController(policy), start, 0.6)
    b = run_fall(robot, JointPolicyController(graph), start, 0.6)
    assert b["max_impulse"] == pytest.approx(a["max_impulse"], rel=0.05) and len(b["query_s"]) == len(a["query_s"])
