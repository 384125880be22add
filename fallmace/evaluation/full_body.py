"""Full-body evaluation: stance x push scenarios under Unplanned, DP and the policy, the 2017 cases, profiles, filmstrips.

Every controller gets the same push phase; the abstract initial state measured
at its end (``falls.push_phase``) is the push mapping that replaces the push
estimate of docs/model.md. Figures per fall: the max 20 ms impulse (N s), the
contact sequence (parts in order of first floor contact, each with its own
largest window) and the head accelerometer's peak (G).
"""

from __future__ import annotations

import jax
import numpy as np

from fallmace.body import falls
from fallmace.evaluation.controllers import DP, FINETUNED, JOINT, POLICY, REFLEX, UNPLANNED, Controller, Subject
from fallmace.infra import sharding

__all__ = ["CONTROLLERS", "FINETUNED", "JOINT", "REFLEX", "run_scenarios", "scenario_rows", "sweep_summary"]

CONTROLLERS = (UNPLANNED, DP, POLICY)
"""A MACE run's controllers (the paper's three)."""


def run_scenarios(subject: Subject, controllers: list[Controller], stance: np.ndarray, push: np.ndarray,
                  duration_s: float = falls.DURATION_S, trace: bool = False, mesh=None, start: falls.Starts | None = None,
                  hold_s: float = 0.1, settle: str = "stance", last_parts: tuple[int, ...] = ()):
    """(B,) scenarios on ``subject``'s robot under each of ``controllers`` (``evaluation.controllers``): ({name:
    FallSummary}, {name: trace}, measured s0).

    The scenarios are the stances' keyframes pushed for 0.1 s, or ``start`` (``falls.Starts``, e.g. randomised; its
    pose held for ``hold_s`` s); every controller gets the same push phase. ``settle``: the planning controllers'
    pose where no contact is being prepared (``controllers.SETTLE``); ``last_parts``: parts after whose landing they
    plan nothing more. They are sharded over ``mesh`` (default: all of this process's devices), padded to a multiple
    of its devices; the padding is dropped from every result.
    """
    mesh = sharding.make_mesh() if mesh is None else mesh
    if start is None:
        start = falls.starts(subject.scene, stance, push)
    start, n = sharding.put_batch(jax.tree.map(np.asarray, start), mesh)
    sims, s0 = falls.push_starts(subject.scene, start, hold_s)
    out, traces = {}, {}
    for c in controllers:
        out[c.name], traces[c.name] = c.run(subject, sims, s0, start, duration_s=duration_s, trace=trace, settle=settle,
                                            last_parts=tuple(last_parts))
    real = lambda tree: jax.tree.map(lambda x: np.asarray(x)[:n], tree)  # noqa: E731
    in_order = lambda d: {c: d[c] for c in out}  # noqa: E731  (tree maps sort a dict's keys)
    return in_order(real(out)), (in_order(real(traces)) if trace else traces), real(s0)


def sequence_text(names, summary, i: int) -> str:
    """'hands 0.56 > head 0.54': parts in order of first floor contact (not the initial support), with their impulses."""
    ft = summary.first_touch[i]
    order = [k for k in np.argsort(ft) if np.isfinite(ft[k]) and k < len(names)]
    items = [f"{names[k]} {summary.part_window_impulse[i][k]:.2f}" for k in order]
    return " > ".join(items) if items else "(no new contact)"


def scenario_rows(spec, stance, push, results, s0) -> list[dict]:
    """One row per scenario and controller: stance, push, the measured initial state, contacts, figures."""
    names = spec.part_names
    stances = spec.stances
    head = names.index("head") if "head" in names else None
    rows = []
    for i in range(len(stance)):
        base = {"stance": stances[int(stance[i])].name, "push_N": float(push[i]), "theta1_0": float(s0.theta1[i]),
                "dtheta1_0": float(s0.dtheta1[i]), "r1_0": float(s0.r1[i])}
        for c in results:
            s = results[c]
            rows.append(base | {"controller": c, "contacts": sequence_text(names, s, i),
                                "max_impulse": float(s.max_window_impulse[i]),
                                "head_peak_g": float(s.peak_accel_g[i]),
                                "max_torso_pitch_deg": float(np.degrees(s.max_torso_pitch[i])),
                                "max_torso_tilt_deg": float(np.degrees(s.max_torso_tilt[i])),
                                "tumbled": bool(s.tumbled[i]),
                                "head_contact": head is not None and bool(np.isfinite(s.first_touch[i][head]))})
    return rows


def sweep_summary(rows: list[dict]) -> dict:
    """Mean max impulse and head peak per controller and stance, the policy's and DP's reduction against Unplanned,
    and the falls that tumbled over the head (rows without a ``tumbled`` field count as not tumbled)."""
    out = {}
    stances = list(dict.fromkeys(r["stance"] for r in rows))
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    for st in stances + ["all"]:
        out[st] = controller_figures([r for r in rows if st == "all" or r["stance"] == st], controllers)
        mean = out[st]["mean_max_impulse"]
        out[st] |= {f"{c}_reduction_vs_unplanned": 1 - mean[c] / mean["unplanned"] for c in controllers if c != "unplanned"}
    return out


def controller_figures(sub: list[dict], controllers: list[str]) -> dict:
    """Of the rows ``sub``: each controller's mean max impulse and head peak, its tumbles and its falls that touched
    the floor with the head part (robot.toml's "head": the head and chest on the BioloidGP; rows without a
    ``tumbled`` or ``head_contact`` field count as neither), and the falls per controller."""
    per = {c: [r for r in sub if r["controller"] == c] for c in controllers}
    return {"mean_max_impulse": {c: float(np.mean([r["max_impulse"] for r in v])) for c, v in per.items()},
            "mean_head_peak_g": {c: float(np.mean([r["head_peak_g"] for r in v])) for c, v in per.items()},
            "tumbles": {c: int(sum(bool(r.get("tumbled", False)) for r in v)) for c, v in per.items()},
            "head_contacts": {c: int(sum(bool(r.get("head_contact", False)) for r in v)) for c, v in per.items()},
            "n_falls": len(per[controllers[0]])}


def direction_summary(rows: list[dict], sectors: int = 8) -> list[dict]:
    """Mean max impulse, head peak and tumbles per push-direction sector and controller, from rows with a
    ``push_angle_deg`` field (0° a push from behind, forward; positive turns it to the robot's left); sectors are
    ``360/sectors`` wide, centred on multiples of that width, each holding the directions in [centre - width/2,
    centre + width/2). Each entry: ``{"direction_deg", "n_falls", "mean_max_impulse": {c: ..},
    "mean_head_peak_g": {c: ..}, "tumbles": {c: ..}}``; empty sectors are left out."""
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    return [{"direction_deg": centre} | controller_figures(sub, controllers) for centre, sub in by_sector(rows, sectors)]


def by_sector(rows: list[dict], sectors: int = 8) -> list[tuple[float, list[dict]]]:
    """(centre (°), rows) of each non-empty push-direction sector, as ``direction_summary`` bins them."""
    width = 360.0 / sectors
    out = []
    for k in range(sectors):
        centre = ((k * width + 180.0) % 360.0) - 180.0
        sub = [r for r in rows if -width / 2 <= ((r["push_angle_deg"] - centre + 180.0) % 360.0) - 180.0 < width / 2]
        if sub:
            out.append((float(centre), sub))
    return out


def landings(contacts: str, feet) -> list[str]:
    """The parts of a row's contact sequence (``"l_toe 0.11 > hands 0.04 > knees 0.97"``) that land beyond the
    ``feet`` (names), in their order."""
    feet = set(feet)
    return [p for p in (c.split()[0] for c in contacts.split(" > ") if c.strip()) if p not in feet]


def contact_sectors(rows: list[dict], feet, sectors: int = 8) -> list[dict]:
    """Which parts land first and second beyond the feet, per push-direction sector and controller, from rows with
    ``push_angle_deg`` and ``contacts`` (a fall with fewer landings counts "none"). Each entry:
    ``{"direction_deg", "n_falls", "first": {c: [[part, share], ..]}, "second": {c: ..}, "head_contacts": {c: n}}``,
    the parts by falling share (the two most common)."""
    controllers = list(dict.fromkeys(r["controller"] for r in rows))
    out = []
    for centre, sub in by_sector(rows, sectors):
        entry = {"direction_deg": centre, "n_falls": 0, "first": {}, "second": {}, "head_contacts": {}}
        for c in controllers:
            mine = [r for r in sub if r["controller"] == c]
            seqs = [landings(r["contacts"], feet) + ["none", "none"] for r in mine]
            entry["n_falls"] = len(mine)
            for k, key in enumerate(("first", "second")):
                names = [s[k] for s in seqs]
                common = sorted(set(names), key=lambda n: (-names.count(n), n))[:2]
                entry[key][c] = [[n, names.count(n) / len(names)] for n in common]
            entry["head_contacts"][c] = int(sum(bool(r.get("head_contact", False)) for r in mine))
        out.append(entry)
    return out
