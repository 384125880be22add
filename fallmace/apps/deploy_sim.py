"""Run an exported policy as a robot runs it, in CPU MuJoCo (float64) with numpy alone, and compare it with MJX.

The policy is called at every servo step from what the robot senses (encoders,
IMU, head accelerometer, feet touch sensors, the state estimate of its
observation) and queried at its control rate, with optional sensor noise and
action delay (``fallmace.sim.loop``). ``--starts EVAL_DIR`` replays the
randomised set of a ``fallmace eval --full-body --random-falls N`` run (its
perturbed robots too) and writes the sim-to-sim table against that
evaluation's MJX figures of the same controller. Writes deploy_falls.csv,
deploy_sim.json, deploy_sim.md (and videos with ``--video``).
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from fallmace.sim.config import DeploySimConfig

PROG = "fallmace deploy-sim"
SHIPPED = {"robot": "joint_policy.npz", "robot:any": "joint_policy_any.npz"}
"""The joint-space policies a robot folder ships, by name (``evaluation.controllers.SHIPPED_JOINT``)."""


def export_path(name: str, shipped: pathlib.Path | None, file_name: str) -> pathlib.Path:
    """The file a policy name means: ``shipped`` (the robot folder's) where given, a run directory's ``file_name``,
    or the file itself."""
    path = shipped if shipped is not None else pathlib.Path(name)
    return path / file_name if path.is_dir() else path


def loaded(policy: str, path: pathlib.Path, what: str, load, spec):
    """``load(path)``, refused by name where the file is missing or made for another robot than ``spec``'s."""
    if not path.is_file():
        raise ValueError(f"policy {policy!r}: no {what} at {path}")
    obj = load(path)
    if obj.meta.get("robot") != spec.name:
        raise ValueError(f"policy {policy!r} was made for robot {obj.meta.get('robot')!r}, not {spec.name!r}")
    return obj


def controller_of(cfg: DeploySimConfig, spec, out: pathlib.Path):
    """The controller ``cfg.policy`` names (its ``name``: its column in an MJX evaluation's tables); an ONNX
    backend's graph is written into ``out``."""
    from fallmace.deploy.joint_policy import JointPolicy
    from fallmace.sim.loop import JointPolicyController, Unplanned

    if cfg.policy == "unplanned":
        return Unplanned()
    folder = pathlib.Path(spec.folder)
    if cfg.policy.startswith("reflex:"):
        from fallmace.deploy.reflex import ReflexSchedule
        from fallmace.sim.loop import ReflexController

        name = cfg.policy.removeprefix("reflex:")
        path = export_path(name, folder / "reflex.npz" if name == "robot" else None, "reflex.npz")
        return ReflexController(loaded(cfg.policy, path, "reflex file", ReflexSchedule.load, spec))
    path = export_path(cfg.policy, folder / SHIPPED[cfg.policy] if cfg.policy in SHIPPED else None, "joint_policy.npz")
    policy = loaded(cfg.policy, path, "joint-policy export", JointPolicy.load, spec)
    if cfg.backend == "onnx":
        try:
            from fallmace.deploy.onnx_export import OnnxJointPolicy, write_onnx
        except ImportError as e:
            raise ValueError(f"backend onnx: {e}; pip install fallmace[onnx]") from None
        policy = OnnxJointPolicy(write_onnx(policy, out / "joint_policy.onnx"))
    return JointPolicyController(policy, guards=cfg.guards)


def falls_of(cfg: DeploySimConfig, robot):
    """(starts, duration s, push phase s, the evaluation directory or None, its table of the same falls or None)."""
    from fallmace.sim.compare import sweep_starts
    from fallmace.sim.loop import starts_from_file

    if cfg.starts == "sweep":
        return sweep_starts(robot), cfg.duration_s or 1.5, 0.1, None, None
    ev = pathlib.Path(cfg.starts)
    wanted = "random_falls.npz" if cfg.set == "random" else "full_body_sweep.csv"
    if not (ev / wanted).is_file() or not (ev / "full_body.json").is_file():
        raise ValueError(f"starts {cfg.starts!r}: not 'sweep' nor an evaluation directory with {wanted} and "
                         f"full_body.json (fallmace eval RUN --full-body --random-falls N)")
    summary = json.loads((ev / "full_body.json").read_text())
    duration = cfg.duration_s or float(summary.get("duration_s", 1.5))
    if cfg.set == "sweep":
        return sweep_starts(robot, summary["pushes_N"]), duration, 0.1, ev, ev / "full_body_sweep.csv"
    with np.load(ev / "random_falls.npz") as z:
        starts = starts_from_file({k: z[k] for k in z.files})
    if starts and starts[0].qpos.shape != (robot.model.nq,):
        raise ValueError(f"starts {cfg.starts!r}: its falls have {starts[0].qpos.shape[0]} qpos entries, robot "
                         f"{robot.spec.name!r} has {robot.model.nq}: pass the evaluation's --robot")
    hold = float(summary["random"]["config"]["push_s_max"])
    return starts, duration, hold, ev, ev / "random_falls.csv"


def main(cfg: DeploySimConfig) -> dict:
    from fallmace.infra.storage import atomic_write_text
    from fallmace.model.robot import load_robot
    from fallmace.sim import compare
    from fallmace.sim.loop import CpuRobot, run_fall
    from fallmace.sim.video import write_video

    try:
        spec = load_robot(cfg.robot)
        robot = CpuRobot(spec)
        starts, duration, hold, ev, table = falls_of(cfg, robot)
        tag = pathlib.Path(cfg.policy.replace(":", "_")).stem.strip("._") or "policy"
        default = ev / f"deploy_sim_{cfg.set}_{tag}" if ev else pathlib.Path("runs") / f"deploy-sim-{tag}"
        out = pathlib.Path(cfg.out) if cfg.out else default
        out.mkdir(parents=True, exist_ok=True)
        controller = controller_of(cfg, spec, out)
    except (OSError, ValueError) as e:
        raise SystemExit(f"{PROG}: {e}") from None
    starts = starts[: cfg.limit] if cfg.limit else starts
    print(f"{len(starts)} falls of {duration} s in CPU MuJoCo, {controller.name} ({cfg.policy}) on {spec.name}")
    t0 = time.perf_counter()
    rows, queries = compare.deploy_falls(robot, controller, starts, duration, hold, cfg.obs_noise, cfg.delay_s, cfg.seed,
                                         log=print)
    wall = time.perf_counter() - t0
    summary = {"robot": spec.name, "controller": controller.name, "policy": cfg.policy, "starts": cfg.starts,
               "set": cfg.set if ev is not None else "sweep",
               "n_falls": len(rows), "duration_s": duration, "hold_s": hold, "obs_noise": cfg.obs_noise,
               "delay_s": cfg.delay_s, "guards": cfg.guards, "backend": cfg.backend, "wall_s": round(wall, 2),
               "mean_max_impulse": float(np.mean([r["max_impulse"] for r in rows])),
               "mean_head_peak_g": float(np.mean([r["head_peak_g"] for r in rows])),
               "tumbles": int(sum(r["tumbled"] for r in rows)), "head_contacts": int(sum(r["head_contact"] for r in rows)),
               "latency": compare.latency(queries)}
    if ev is not None and cfg.compare:
        mjx = compare.read_mjx_rows(table, controller.name)[: len(rows)]
        summary["sim2sim"] = compare.sim2sim(rows, mjx)
    for i in cfg.video:
        if i >= len(starts):
            raise SystemExit(f"{PROG}: video {i}: the set has {len(starts)} falls")
        r = run_fall(robot, controller, starts[i], duration, hold, cfg.obs_noise, cfg.delay_s, trace=True)
        from fallmace.sim.robot import push_direction

        side = push_direction(robot.ix.forward, robot.ix.up, starts[i].push_angle)
        written = write_video(out / f"fall_{i}_{controller.name}", robot.model, r["qpos"], r["time"], side,
                              distance=spec.camera_distance * 1.4, height=spec.camera_height)
        summary.setdefault("videos", []).append(written.name)
    atomic_write_text(out / "deploy_falls.csv", compare.csv_text(rows))
    atomic_write_text(out / "deploy_sim.json", json.dumps(summary, indent=2, default=float) + "\n")
    atomic_write_text(out / "deploy_sim.md", compare.markdown(summary))
    print(compare.markdown(summary))
    print(f"written: {out}")
    return summary


def cli(args=None) -> None:
    """``fallmace deploy-sim``."""
    from fallmace.infra.cli import parse_plain

    main(parse_plain(DeploySimConfig, args, __doc__.split("\n\n")[0], PROG))
