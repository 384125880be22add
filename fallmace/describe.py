"""Plain-text descriptions of a robot spec and of a fall, for terminals and logs."""

from __future__ import annotations

import numpy as np

from fallmace.abstract import REASONS
from fallmace.feasibility import KinematicTables
from fallmace.fall import FallResult
from fallmace.robot import RobotSpec


def describe_robot(spec: RobotSpec, tables: KinematicTables) -> str:
    names = spec.part_names
    lines = [
        f"robot {spec.name}: m = {spec.mass:.4f} kg, I = {spec.inertia:.5f} kg m^2 (point masses, zero pose), "
        f"height {spec.height:.4f} m",
        f"  experts ({spec.n_experts}): {', '.join(names[:spec.n_experts])}; pivot-only: {', '.join(names[spec.n_experts:]) or '-'}",
        "  body-part distance to the COM, zero pose (m): "
        + ", ".join(f"{n} {d:.3f}" for n, d in zip(names, np.hypot(*spec.zero_pose_points.T))),
        "  stances:",
    ]
    for s in spec.stances:
        lines.append(f"    {s.name:<11} pivot {names[s.contact]:<6} theta1 {s.theta1:+.4f} rad  r1 {s.r1:.4f} m  "
                     f"I {s.inertia:.5f} kg m^2  dtheta1 in [{s.dtheta1_range[0]}, {s.dtheta1_range[1]}] rad/s")
    source = "cache" if tables.from_cache else "built now"
    lines.append(f"  kinematic tables ({source}, {tables.config.n_samples} poses, "
                 f"{tables.config.r_bins}x{tables.config.r_bins}x{tables.config.theta2_bins} cells each):")
    for (c1, c2), size, (lo, hi) in zip(tables.edges, tables.sizes, tables.theta2_range):
        lines.append(f"    {names[c1]:>6} -> {names[c2]:<6} {int(size):5d} cells  theta2 in [{lo:.2f}, {hi:.2f}] "
                     f"rad  theta2_hat {spec.theta2_hat[c1, c2]:+.2f}")
    return "\n".join(lines)


def describe_fall(spec: RobotSpec, parts, result: FallResult) -> str:
    """A single (unbatched) fall: its contact sequence with each contact's action and impulse."""
    names = spec.part_names
    r = result
    lines = []
    s0 = r.states
    lines.append(f"start: pivot {names[int(s0.c1[0])]}, theta1 {float(s0.theta1[0]):+.3f} rad, "
                 f"dtheta1 {float(s0.dtheta1[0]):.3f} rad/s, r1 {float(s0.r1[0]):.3f} m")
    for k in range(len(parts)):
        if not bool(r.taken[k]):
            break
        s = r.states
        c1, c2 = names[int(s.c1[k])], names[int(parts[k])]
        if bool(r.landed[k]):
            lines.append(f"  {c1} -> {c2}: lands at t = {float(s.t[k + 1]):.3f} s, impulse {float(r.impulses[k]):.4f} N s")
        elif not bool(r.feasible[k]):
            why = ", ".join(v for bit, v in REASONS.items() if int(r.reasons[k]) & bit)
            j = float(r.impulses[k])
            after = f"torso impulse {j:.4f} N s" if j > 0 else "the body rotates back"
            lines.append(f"  {c1} -> {c2}: infeasible ({why}); no stopper: {after}")
        else:
            lines.append(f"  {c1}: the fall ends before {c2} lands (impulse {float(r.impulses[k]):.4f} N s)")
    if float(r.terminal_impulse) > 0:
        lines.append(f"  plan exhausted: torso impulse {float(r.terminal_impulse):.4f} N s")
    outcome = "stopped (rotates back)" if bool(r.stopped) else "failed (lies flat)"
    lines.append(f"  {outcome}; max impulse {float(r.max_impulse):.4f} N s, min reward {float(r.min_reward):.4f}")
    return "\n".join(lines)
