"""Export a joint-space policy (joint_policy.npz) to ONNX, with its normaliser, scaling and ranges in the graph.

``fallmace export-onnx POLICY [--out FILE]``: POLICY is a joint_policy.npz, a
fallmace ppo run directory, or robot / robot:any with ``--robot``. Checks the
graph against the numpy policy on random observations before it returns
(``fallmace.deploy.onnx_export``; needs ``pip install fallmace[onnx]``).
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
from tyro.conf import Positional

PROG = "fallmace export-onnx"


@dataclasses.dataclass(frozen=True)
class ExportOnnxConfig:
    """fallmace export-onnx: a joint-space policy as an ONNX graph (docs/deploy.md)."""

    policy: Positional[str]
    """A joint_policy.npz, a fallmace ppo run directory, or robot / robot:any (the robot folder's)."""
    robot: str = "bioloidgp"
    """The robot folder whose shipped policy robot / robot:any names."""
    out: str = ""
    """The .onnx file to write (default: beside the export, its name with .onnx)."""
    check_samples: int = 10_000
    """Random observations the graph is checked on against the numpy policy (max difference printed)."""


def main(cfg: ExportOnnxConfig) -> pathlib.Path:
    from fallmace.apps.deploy_sim import SHIPPED, export_path
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.model.robot import load_robot

    try:
        shipped = pathlib.Path(load_robot(cfg.robot).folder) / SHIPPED[cfg.policy] if cfg.policy in SHIPPED else None
        path = export_path(cfg.policy, shipped, "joint_policy.npz")
        policy = JointPolicy.load(path)
        from fallmace.deploy.onnx_export import OnnxJointPolicy, write_onnx
    except ImportError as e:
        raise SystemExit(f"{PROG}: {e}; pip install fallmace[onnx]") from None
    except (OSError, ValueError) as e:
        raise SystemExit(f"{PROG}: {e}") from None
    out = pathlib.Path(cfg.out) if cfg.out else path.with_suffix(".onnx")
    write_onnx(policy, out)
    rng = np.random.default_rng(0)
    obs = policy.mean + policy.std * rng.standard_normal((cfg.check_samples, policy.observation_size))
    start = rng.uniform(policy.ctrl_lo, policy.ctrl_hi, (cfg.check_samples, policy.action_size))
    diff = float(np.abs(OnnxJointPolicy(out).targets(obs, start) - policy.targets(obs, start)).max())
    print(f"wrote {out}: the targets of {cfg.check_samples} random observations within {diff:.2e} rad of the numpy policy")
    return out


def cli(args=None) -> None:
    """``fallmace export-onnx``."""
    from fallmace.infra.cli import parse_plain

    main(parse_plain(ExportOnnxConfig, args, __doc__.split("\n\n")[0], PROG))
