"""The joint-space policy's query at batch 1 on one thread: numpy (``JointPolicy.targets``) against its ONNX graph
in onnxruntime (intra- and inter-op threads 1), p50 / p99 / max over many queries of real observations' scale.

    python benchmarks/onnx_latency.py [--policy fallmace/robots/bioloidgp/joint_policy.npz] [--queries 20000]

Set OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 for numpy's one thread (the figures in BENCHMARKS.md were taken so).
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time

import numpy as np


def timed(f, obs, start, n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        f(obs[i % len(obs)], start)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def main() -> None:
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.deploy.onnx_export import OnnxJointPolicy, write_onnx

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", default=str(pathlib.Path(__file__).parents[1] / "fallmace/robots/bioloidgp/joint_policy.npz"))
    ap.add_argument("--queries", type=int, default=20_000)
    args = ap.parse_args()
    policy = JointPolicy.load(args.policy)
    graph = OnnxJointPolicy(write_onnx(policy, pathlib.Path(tempfile.mkdtemp()) / "p.onnx"), threads=1)
    rng = np.random.default_rng(0)
    obs = policy.mean + policy.std * rng.standard_normal((1000, policy.observation_size))
    start = np.zeros(policy.action_size)
    for name, f in (("numpy", policy.targets), ("onnxruntime", graph.targets)):
        timed(f, obs, start, 500)  # warm
        us = timed(f, obs, start, args.queries)
        print(f"{name:12s} batch 1: p50 {np.percentile(us, 50):7.1f} us  p99 {np.percentile(us, 99):7.1f} us  "
              f"max {us.max():8.1f} us  ({args.queries} queries)")


if __name__ == "__main__":
    main()
