"""Plots of a training run (matplotlib, headless)."""

from __future__ import annotations

import pathlib


def training_curve(path: pathlib.Path, iterations, rewards, dp_reward: float, title: str = "") -> None:
    """Average minimal reward of the evaluation states over iterations, with the DP's average as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    ax.plot(iterations, rewards, marker="o", ms=3, label="MACE policy")
    ax.axhline(dp_reward, color="C3", ls="--", label=f"DP ({dp_reward:.3f})")
    ax.set_xlabel("iteration")
    ax.set_ylabel("average reward 1/(1 + max impulse)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _axes():
    plt = _pyplot()
    return plt.subplots(figsize=(6, 3.6), dpi=120)


def _finish(path: pathlib.Path, fig, ax, xlabel: str, ylabel: str, title: str, legend: dict | None) -> None:
    """Labels, legend (``ax.legend``'s keywords; None: drawn already), grid, title; save and close."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if legend is not None:
        ax.legend(**legend)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    _pyplot().close(fig)


def reward_histogram(path: pathlib.Path, policy_reward, dp_reward, title: str = "") -> None:
    """Histogram of the minimal reward per fall for both methods (the paper's reward-distribution figure)."""
    import numpy as np

    fig, ax = _axes()
    bins = np.linspace(0, 1, 41)
    ax.hist(dp_reward, bins=bins, alpha=0.6, color="C3", label=f"DP (mean {np.mean(dp_reward):.3f})")
    ax.hist(policy_reward, bins=bins, alpha=0.6, color="C0", label=f"MACE policy (mean {np.mean(policy_reward):.3f})")
    _finish(path, fig, ax, "reward 1/(1 + max impulse)", "falls", title, {"loc": "upper left"})


def impulse_vs_dtheta1(path: pathlib.Path, dtheta1, policy_impulse, dp_impulse, title: str = "") -> None:
    """Max impulse of each fall against its initial angular velocity, both methods."""
    fig, ax = _axes()
    ax.scatter(dtheta1, dp_impulse, s=6, alpha=0.6, color="C3", label="DP")
    ax.scatter(dtheta1, policy_impulse, s=6, alpha=0.6, color="C0", label="MACE policy")
    _finish(path, fig, ax, "initial angular velocity θ̇1 (rad/s)", "max impulse (N s)", title, {"loc": "upper left"})


def sweep_plot(path: pathlib.Path, rows: list[dict], title: str = "") -> None:
    """Mean max impulse against initial angular velocity per stance, both methods (rows of ``eval.py --sweep``)."""
    fig, ax = _axes()
    for i, stance in enumerate(dict.fromkeys(r["stance"] for r in rows)):
        sub = [r for r in rows if r["stance"] == stance]
        x = [r["dtheta1"] for r in sub]
        ax.plot(x, [r["dp_mean_max_impulse"] for r in sub], ls="--", color=f"C{i}", label=f"{stance}: DP")
        ax.plot(x, [r["policy_mean_max_impulse"] for r in sub], marker="o", ms=3, color=f"C{i}", label=f"{stance}: policy")
    _finish(path, fig, ax, "initial angular velocity θ̇1 (rad/s)", "mean max impulse (N s)", title, {"fontsize": 7})


def transfer_plot(path: pathlib.Path, rows: list[dict]) -> None:
    """The transfer table at a glance: measured against predicted impulse and contact time, per controller (dots
    where the part landed as planned, crosses where another part did)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for c, color in (("dp", "C1"), ("policy", "C0")):
        for match, marker in ((True, "o"), (False, "x")):
            sub = [r for r in rows if r["controller"] == c and r["part_match"] == match and r["predicted_part"]
                   and r["measured_part"]]
            if not sub:
                continue
            label = f"{c} ({'part as planned' if match else 'other part'})"
            axes[0].scatter([r["predicted_impulse"] for r in sub], [r["measured_impulse"] for r in sub], s=14,
                            marker=marker, color=color, alpha=0.7, label=label)
            axes[1].scatter([r["predicted_time_s"] for r in sub], [r["measured_time_s"] for r in sub], s=14, marker=marker,
                            color=color, alpha=0.7, label=label)
    for ax, unit in ((axes[0], "impulse (N s)"), (axes[1], "contact time (s)")):
        lim = [0.0, max([1e-3, *ax.get_xlim(), *ax.get_ylim()])]
        ax.plot(lim, lim, color="0.5", lw=0.8, ls="--")
        ax.set_xlabel(f"predicted {unit}")
        ax.set_ylabel(f"measured {unit}")
        ax.grid(alpha=0.3)
    axes[0].set_title("impulse of each planned contact")
    axes[1].set_title("time of each planned contact")
    if any(a.get_legend_handles_labels()[0] for a in axes):
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def finetune_curve(path: pathlib.Path, iterations, values, start: float, title: str = "") -> None:
    """The validation falls' mean max impulse over the fine-tuning iterations, the starting policy's as a line."""
    fig, ax = _axes()
    ax.plot(iterations, values, marker="o", ms=3, label="fine-tuned policy")
    ax.axhline(start, color="C0", ls="--", lw=1, label=f"abstract-only policy ({start:.3f})")
    _finish(path, fig, ax, "fine-tuning iteration", "mean max impulse (N s)", title, {"fontsize": 8})


def ppo_curve(path: pathlib.Path, rows: list[dict], title: str = "") -> None:
    """PPO's evaluation falls over training: mean max impulse (N s, left axis) and mean head peak (G, right axis)
    against environment steps, Unplanned's on the same falls as dashed lines; below them, where the rows have it,
    the share of the falls that tumbled over the head (%)."""
    steps = [r["step"] for r in rows]
    tumbles = [r.get("episode_tumbled") for r in rows]
    plt = _pyplot()
    if any(t is not None for t in tumbles):
        fig, (ax, low) = plt.subplots(2, 1, figsize=(6, 4.6), dpi=120, sharex=True, height_ratios=(3, 1.2))
        low.plot(steps, [float("nan") if t is None else 100 * t for t in tumbles], marker="^", ms=3, color="C2",
                 label="PPO policy")
        base = rows[0].get("unplanned_episode_tumbled")
        if base is not None:
            low.axhline(100 * base, color="C2", ls="--", lw=1, label="Unplanned")
        low.set_ylabel("tumbles (%)")
        low.set_ylim(bottom=0)
        low.grid(alpha=0.3)
        low.legend(fontsize=7, loc="upper right")
        low.set_xlabel("environment steps")
        xlabel = ""  # on the lower panel
    else:
        fig, ax = _axes()
        xlabel = "environment steps"
    ax.plot(steps, [r.get("episode_max_impulse", float("nan")) for r in rows], marker="o", ms=3, color="C0",
            label="PPO policy, max impulse")
    base = rows[0].get("unplanned_episode_max_impulse")
    if base is not None:
        ax.axhline(base, color="C0", ls="--", lw=1, label="Unplanned, max impulse (the same falls, start pose held)")
    heads = [r.get("episode_head_peak_g") for r in rows]
    if any(h is not None for h in heads):
        twin = ax.twinx()
        twin.plot(steps, [float("nan") if h is None else h for h in heads], marker="s", ms=3, color="C3",
                  label="PPO policy, head peak")
        head0 = rows[0].get("unplanned_episode_head_peak_g")
        if head0 is not None:
            twin.axhline(head0, color="C3", ls="--", lw=1, label="Unplanned, head peak")
        twin.set_ylabel("mean head peak (G)", color="C3")
        twin.set_ylim(bottom=0)
        # The legend on the twin axes, which are drawn above the first.
        twin.legend(handles=ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0], fontsize=7,
                    loc="upper right", framealpha=0.95)
        _finish(path, fig, ax, xlabel, "mean max impulse (N s)", title, None)
        return
    _finish(path, fig, ax, xlabel, "mean max impulse (N s)", title, {"fontsize": 8})


def reflex_curve(path: pathlib.Path, rows: list[dict], stances, unplanned) -> None:
    """The reflex search's validation mean max impulse per stance over the iterations, Unplanned's as lines."""
    fig, ax = _axes()
    rows = [r for r in rows if "val_max_impulse" in r]
    for i, name in enumerate(stances):
        ax.plot([r["iteration"] for r in rows], [r["val_max_impulse"][i] for r in rows], marker="o", ms=3, color=f"C{i}",
                label=f"reflex, {name}")
        ax.axhline(unplanned[i], color=f"C{i}", ls="--", lw=1, label=f"Unplanned, {name} ({unplanned[i]:.3f})")
    _finish(path, fig, ax, "cross-entropy iteration", "validation mean max impulse (N s)", "", {"fontsize": 7})


def direction_plot(path: pathlib.Path, directions: list[dict], names: dict) -> None:
    """Mean max impulse against push direction (polar; 0° a push from behind, counter-clockwise to the robot's
    left), one closed line per controller, from ``full_body.direction_summary``."""
    import numpy as np

    plt = _pyplot()
    fig = plt.figure(figsize=(5, 5), dpi=110)
    ax = fig.add_subplot(projection="polar")
    angle = np.radians([d["direction_deg"] for d in directions] + [directions[0]["direction_deg"]])
    for c, label in names.items():
        values = [d["mean_max_impulse"][c] for d in directions]
        ax.plot(angle, values + values[:1], marker="o", ms=3, label=label)
    ax.set_theta_zero_location("N")
    ax.set_title("mean max impulse (N s) by push direction", fontsize=9)
    ax.legend(fontsize=7, loc="lower left", bbox_to_anchor=(-0.1, -0.12))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
