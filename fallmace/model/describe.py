"""Plain-text description of a robot spec, for terminals and logs."""

from __future__ import annotations

import numpy as np

from fallmace.model.feasibility import KinematicTables
from fallmace.model.robot import RobotSpec


def describe_robot(spec: RobotSpec, tables: KinematicTables) -> str:
    names = spec.part_names
    lines = [
        f"robot {spec.name}: m = {spec.mass:.4f} kg, I = {spec.inertia:.5f} kg m^2 (point masses, zero pose), "
        f"height {spec.height:.4f} m",
        f"  experts ({spec.n_experts}): {', '.join(names[:spec.n_experts])}; "
        f"pivot-only: {', '.join(names[spec.n_experts:]) or '-'}",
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
