"""The joint-space policy as an ONNX graph, for robot stacks that load ONNX (``pip install fallmace[onnx]``).

    write_onnx(JointPolicy.load("joint_policy.npz"), "joint_policy.onnx")
    policy = OnnxJointPolicy.load("joint_policy.npz", "joint_policy.onnx")   # JointPolicy's interface, onnxruntime

The graph holds the whole query of ``JointPolicy.targets``: the observation
normaliser and its clip, the MLP (swish between layers), the tanh of the mean,
the action scale, the start targets' offset and the actuators' ranges. Inputs
``observation`` (batch, O) and ``start_targets`` (batch, nu), float32, with a
symbolic batch dimension; outputs ``targets`` (batch, nu) rad and ``action``
(batch, nu) in [-1, 1]. The export's meta (actuators, control rate, guards'
settings) rides along as the model's metadata ``fallmace_meta`` (JSON), so the
guards (``GuardedJointPolicy``) run unchanged on top of it.
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np

from fallmace.deploy.joint_policy import JointPolicy

OPSET = 17


def onnx_model(policy: JointPolicy):
    """The ``onnx.ModelProto`` of ``policy``'s query (module docstring)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    f32 = np.float32
    inits = [numpy_helper.from_array(np.asarray(v, f32), name) for name, v in (
        ("obs_mean", policy.mean), ("obs_std", policy.std), ("clip_lo", -min(policy.obs_clip, 3.0e38)),
        ("clip_hi", min(policy.obs_clip, 3.0e38)), ("action_scale", policy.action_scale),
        ("ctrl_lo", policy.ctrl_lo), ("ctrl_hi", policy.ctrl_hi))]
    inits.append(numpy_helper.from_array(np.asarray([0], np.int64), "zero"))
    inits.append(numpy_helper.from_array(np.asarray([policy.action_size], np.int64), "nu"))
    inits.append(numpy_helper.from_array(np.asarray([1], np.int64), "axis1"))
    nodes = [helper.make_node("Sub", ["observation", "obs_mean"], ["centred"]),
             helper.make_node("Div", ["centred", "obs_std"], ["scaled"]),
             helper.make_node("Max", ["scaled", "clip_lo"], ["floored"]),
             helper.make_node("Min", ["floored", "clip_hi"], ["h0"])]
    h = "h0"
    for i, (w, b) in enumerate(policy.layers):
        inits += [numpy_helper.from_array(np.asarray(w, f32), f"w{i}"), numpy_helper.from_array(np.asarray(b, f32), f"b{i}")]
        nodes += [helper.make_node("MatMul", [h, f"w{i}"], [f"mm{i}"]), helper.make_node("Add", [f"mm{i}", f"b{i}"], [f"z{i}"])]
        h = f"z{i}"
        if i < len(policy.layers) - 1:  # swish: x sigmoid(x)
            nodes += [helper.make_node("Sigmoid", [h], [f"s{i}"]), helper.make_node("Mul", [h, f"s{i}"], [f"a{i}"])]
            h = f"a{i}"
    nodes += [helper.make_node("Slice", [h, "zero", "nu", "axis1"], ["loc"]),
              helper.make_node("Tanh", ["loc"], ["action"]),
              helper.make_node("Mul", ["action", "action_scale"], ["offset"]),
              helper.make_node("Add", ["start_targets", "offset"], ["raw"]),
              helper.make_node("Max", ["raw", "ctrl_lo"], ["above"]),
              helper.make_node("Min", ["above", "ctrl_hi"], ["targets"])]
    batch = "batch"
    graph = helper.make_graph(
        nodes, "fallmace_joint_policy",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, [batch, policy.observation_size]),
         helper.make_tensor_value_info("start_targets", TensorProto.FLOAT, [batch, policy.action_size])],
        [helper.make_tensor_value_info("targets", TensorProto.FLOAT, [batch, policy.action_size]),
         helper.make_tensor_value_info("action", TensorProto.FLOAT, [batch, policy.action_size])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="fallmace")
    helper.set_model_props(model, {"fallmace_meta": json.dumps(policy.meta)})
    onnx.checker.check_model(model)
    return model


def write_onnx(policy: JointPolicy, path: str | pathlib.Path) -> pathlib.Path:
    """``policy``'s graph into ``path`` (written whole, then renamed: a reader never sees half a file)."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(onnx_model(policy).SerializeToString())
    os.replace(tmp, path)
    return path


class OnnxJointPolicy(JointPolicy):
    """``JointPolicy`` whose ``action`` and ``targets`` run the ONNX graph in onnxruntime (one thread by default:
    a robot's control loop), the meta and checks as the numpy policy's."""

    def __init__(self, path: str | pathlib.Path, threads: int = 1):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = threads
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        meta = json.loads(self.session.get_modelmeta().custom_metadata_map["fallmace_meta"])
        n = meta["observation_size"]
        # The layers are in the graph; JointPolicy's checks need only the meta and the normaliser's size.
        arrays = {"obs_mean": np.zeros(n), "obs_std": np.ones(n)}
        arrays |= {k: v for i in range(meta["n_layers"]) for k, v in (
            (f"w{i}", np.zeros((1, 2 * meta["action_size"]))), (f"b{i}", np.zeros(1)))}
        super().__init__(arrays, meta)

    def _run(self, obs, start):
        obs = self._checked(obs, "obs", self.observation_size, "fallmace.rl.env.observe's layout, docs/rl.md")
        start = self._checked(start, "start_targets", self.action_size, "one per actuator, rad")
        o = np.atleast_2d(obs).astype(np.float32)
        s = np.broadcast_to(start, (o.shape[0], self.action_size)).astype(np.float32)
        targets, action = self.session.run(None, {"observation": o, "start_targets": s})
        shape = np.broadcast_shapes(obs.shape[:-1], start.shape[:-1]) + (self.action_size,)
        return targets.reshape(shape).astype(np.float64), action.reshape(shape).astype(np.float64)

    def action(self, obs) -> np.ndarray:
        return self._run(obs, np.zeros(self.action_size))[1]

    def targets(self, obs, start_targets) -> np.ndarray:
        return self._run(obs, start_targets)[0]
