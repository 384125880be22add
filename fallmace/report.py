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
