"""The controllers that the full-body evaluation runs, by name: one registry for every kind of run.

A ``Subject`` is the robot that is pushed (its MJX scene and IK) and, where one is evaluated, the MACE run whose DP
planner and policy run on it. A ``Controller`` runs pushed falls to their end. ``fallmace eval RUN --full-body``
reads the run's kind from its directory (``infra.run.run_kind``) and runs Unplanned beside the run's own controller;
``--controllers`` names them all::

    unplanned              the start pose held (the baseline)
    dp                     the DP planner through the IK (needs a MACE run)
    mace, policy           the MACE policy through the IK (needs a MACE run)
    finetuned[:DIR]        a fine-tuned MACE policy (default: the MACE run's finetune/)
    ppo:RUN                a joint-space PPO policy: a run directory, its joint_policy.npz, or robot / robot:any
    reflex:RUN             a fall reflex: a run directory, its reflex.npz, or robot
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Callable

from fallmace.body import falls

UNPLANNED, DP, POLICY, FINETUNED, JOINT, REFLEX = "unplanned", "dp", "policy", "finetuned", "joint", "reflex"
"""The controllers' names in the results (columns, CSV rows, plots)."""
KINDS = ("unplanned", "dp", "mace", "policy", "finetuned", "ppo", "reflex")
"""The kinds ``--controllers`` accepts (``mace`` and ``policy`` are one)."""
SHIPPED_JOINT = {"robot": "joint_policy.npz", "robot:any": "joint_policy_any.npz"}
"""``ppo:``'s names for the PPO policies that the robot folder ships: trained on forward pushes, and on pushes from
every direction (docs/rl.md)."""
SHIPPED_REFLEX = "robot"
"""``reflex:``'s name for the reflex that the robot folder ships (``robots/<name>/reflex.npz``)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Subject:
    """The robot of a full-body evaluation, and the MACE run evaluated on it (None: none)."""

    spec: object
    """``model.robot.RobotSpec``."""
    scene: object
    """``body.scene.Scene``."""
    kin: object
    """``body.ik.Kinematics``."""
    gravity: float
    """Gravity (m/s²) of the abstract model that the reflex's projection uses."""
    robot: str
    """The robot as its runs name it (a folder name under fallmace/robots/ or a path): ``load_robot(robot)``."""
    mace: object = None
    """An ``experiment.TrainedRun`` whose DP and policy can run; None for a run of another kind."""


def subject_of_run(trained, physics=None) -> Subject:
    """The subject of a MACE run (``experiment.TrainedRun``): its robot and the run, simulated with ``physics``
    (``PhysicsConfig``; default: ``PhysicsConfig()``, its backend resolved)."""
    exp = trained.experiment
    scene, kin = exp.body.scene, exp.body.kin
    if physics is not None and physics.resolved() != scene.physics:
        from fallmace.body import ik
        from fallmace.body.scene import make_scene

        scene = make_scene(exp.spec, physics)
        kin = ik.make_kinematics(scene)
    return Subject(spec=exp.spec, scene=scene, kin=kin, gravity=float(exp.model.gravity),
                   robot=str(exp.config.robot), mace=trained)


def subject_of_robot(robot: str, physics=None) -> Subject:
    """The subject of a run without a MACE run (a PPO policy's, a reflex's): the robot alone, simulated with
    ``physics`` (``PhysicsConfig``; default: ``PhysicsConfig()``, its backend resolved)."""
    from fallmace.body import ik
    from fallmace.body.scene import make_scene
    from fallmace.config import ModelConfig
    from fallmace.model.robot import load_robot

    scene = make_scene(load_robot(robot), physics)
    return Subject(spec=scene.spec, scene=scene, kin=ik.make_kinematics(scene), gravity=ModelConfig().gravity,
                   robot=str(robot))


@dataclasses.dataclass(frozen=True, eq=False)
class Controller:
    """A named controller: ``run(subject, sims, s0, start, duration_s, trace, settle, last_parts)`` -> (summaries,
    traces) of the pushed falls ``sims`` (from ``start``, ``falls.Starts``; ``s0`` the abstract state measured at the
    push's end, ``falls.push_starts``)."""

    name: str
    run: Callable
    inputs: object = None
    """What it runs (the joint policy's inputs, the reflex's table, the parameters), for reports."""
    source: str = ""
    """Where it came from (a path, 'robot'), for reports."""


def unplanned() -> Controller:
    return Controller(UNPLANNED, lambda subj, sims, s0, start, duration_s, trace, **_: falls.unplanned_falls(
        subj.scene, sims, duration_s=duration_s, trace=trace))


def _needs_mace(subj: Subject, what: str):
    if subj.mace is None:
        raise ValueError(f"controller {what} needs a MACE run (fallmace eval MACE_RUN ...); this evaluation has none")
    return subj.mace


def dp() -> Controller:
    def run(subj, sims, s0, start, duration_s, trace, settle="stance", last_parts=()):
        exp = _needs_mace(subj, DP).experiment
        (out, tr), _ = falls.dp_falls(subj.scene, subj.kin, exp.planner, sims, s0, duration_s=duration_s, trace=trace,
                                      settle=settle, last_parts=tuple(last_parts))
        return out, tr
    return Controller(DP, run)


def mace_policy(params=None, name: str = POLICY, source: str = "") -> Controller:
    """The MACE policy of the subject's run (``params`` None), or the parameters ``params`` of the same network."""
    def run(subj, sims, s0, start, duration_s, trace, settle="stance", last_parts=()):
        trained = _needs_mace(subj, name)
        exp = trained.experiment
        p = trained.params if params is None else params
        return falls.policy_falls(subj.scene, subj.kin, exp.net, exp.model, p, sims, duration_s=duration_s, trace=trace,
                                  settle=settle, last_parts=tuple(last_parts))
    return Controller(name, run, params, source)


def joint_policy(inputs, name: str = JOINT, source: str = "") -> Controller:
    """A joint-space policy's controller inputs (``rl.controller.JointPolicyInputs``)."""
    def run(subj, sims, s0, start, duration_s, trace, **_):
        from fallmace.rl.controller import joint_policy_falls

        return joint_policy_falls(subj.scene, sims, inputs, duration_s=duration_s, trace=trace)
    return Controller(name, run, inputs, source)


def fall_reflex(table, name: str = REFLEX, source: str = "") -> Controller:
    """A fall reflex (``reflex.controller.Reflex``)."""
    def run(subj, sims, s0, start, duration_s, trace, **_):
        from fallmace.reflex.controller import reflex_falls

        return reflex_falls(subj.scene, subj.kin, table, sims, start.stance, subj.gravity, duration_s=duration_s,
                            trace=trace)
    return Controller(name, run, table, source)


# ----------------------------------------------------------------------------- loading by name


@dataclasses.dataclass(frozen=True)
class JointGuards:
    """How a joint-space policy runs (``EvalConfig``'s ``joint_*`` fields)."""

    guards: bool = True
    onset_deg: float = 5.0
    filter_tau_s: float = 0.15
    filter_from: str = "landing"
    obs_noise: float = 0.0


def load_joint_policy(name: str, subj: Subject, guards: JointGuards = JointGuards()) -> Controller:
    """``ppo:NAME``: a PPO run directory, its ``joint_policy.npz``, or a policy the robot folder ships."""
    from fallmace.rl.controller import load_inputs
    from fallmace.rl.training import EXPORT

    if name in SHIPPED_JOINT:
        path = pathlib.Path(subj.spec.folder) / SHIPPED_JOINT[name]
        if not path.is_file():
            raise ValueError(f"ppo:{name}: robot folder {subj.spec.folder} ships no {path.name}")
    else:
        path = pathlib.Path(name)
        path = path / EXPORT if path.is_dir() else path
    try:
        inputs = load_inputs(path, subj.scene, guards=guards.guards, onset_tilt=math.radians(guards.onset_deg),
                             filter_tau=guards.filter_tau_s, filter_from=guards.filter_from, obs_noise=guards.obs_noise)
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"ppo:{name}: {e}") from None
    return joint_policy(inputs, source=name)


def reflex_path(name: str, robot_folder) -> pathlib.Path:
    """The reflex.npz that ``reflex:NAME`` means: "robot" the one ``robot_folder`` ships, a directory its
    reflex.npz, else the file itself."""
    from fallmace.reflex.controller import REFLEX_FILE, file_of

    if name == SHIPPED_REFLEX:
        path = pathlib.Path(robot_folder) / REFLEX_FILE
        if not path.is_file():
            raise ValueError(f"reflex:robot: robot folder {robot_folder} ships no {REFLEX_FILE}")
        return path
    return file_of(name)


def load_reflex(name: str, subj: Subject) -> Controller:
    """``reflex:NAME``: a reflex run directory (``fallmace reflex``, ``fallmace merge-reflex``), its reflex.npz, or
    the one the robot folder ships."""
    from fallmace.reflex.controller import load

    try:
        return fall_reflex(load(reflex_path(name, subj.spec.folder), subj.scene)[0], source=name)
    except (OSError, KeyError, ValueError) as e:
        raise ValueError(f"reflex:{name}: {e}") from None


def load_finetuned(name: str, subj: Subject) -> Controller:
    """``finetuned[:DIR]``: the policy of a fine-tuning run of the subject's MACE run (default: its finetune/)."""
    from fallmace.experiment import POLICY_FILE, load_policy

    trained = _needs_mace(subj, FINETUNED)
    where = pathlib.Path(name) if name else trained.run_dir / "finetune"
    return mace_policy(load_policy(where / POLICY_FILE, trained.experiment), FINETUNED, str(where))


def parse_controllers(text: str, subj: Subject, guards: JointGuards = JointGuards()) -> list[Controller]:
    """The controllers of a ``--controllers`` list (``unplanned,dp,mace,ppo:RUN,reflex:robot``), in its order; a
    second controller of one kind is named with its position ('joint2'). Refused with the entry that is wrong."""
    out: list[Controller] = []
    for entry in (e.strip() for e in text.split(",")):
        kind, _, arg = entry.partition(":")
        if kind not in KINDS:
            raise ValueError(f"--controllers: unknown controller {entry!r}; known: {', '.join(KINDS)} "
                             f"(ppo:RUN and reflex:RUN name their run)")
        if kind in ("ppo", "reflex") and not arg:
            raise ValueError(f"--controllers: {kind} needs its run: {kind}:RUN_DIR or {kind}:robot")
        if kind == "unplanned":
            c = unplanned()
        elif kind == "dp":
            _needs_mace(subj, DP)
            c = dp()
        elif kind in ("mace", "policy"):
            _needs_mace(subj, POLICY)
            c = mace_policy()
        elif kind == "finetuned":
            c = load_finetuned(arg, subj)
        elif kind == "ppo":
            c = load_joint_policy(arg, subj, guards)
        else:
            c = load_reflex(arg, subj)
        taken = sum(o.name == c.name or o.name.rstrip("0123456789") == c.name for o in out)
        out.append(dataclasses.replace(c, name=f"{c.name}{taken + 1}") if taken else c)
    if not out or out[0].name != UNPLANNED:
        out = [unplanned()] + [c for c in out if c.name != UNPLANNED]  # the baseline every figure is measured against
    return out
