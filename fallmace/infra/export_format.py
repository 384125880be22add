"""The contract between the trainer's export and the numpy deployment: the format tag and the filter's candidate grid.

Both sides import it; it imports numpy alone, so the deployment stays free of JAX.
"""

from __future__ import annotations

import numpy as np

EXPORT_FORMAT = "fallmace-policy-3"
"""``meta["format"]`` of a ``policy.npz``; a file with another tag is refused (3: the whole input normalisation is saved)."""


def offsets(n: int, window: float) -> np.ndarray:
    """n odd offsets evenly over [-window, window], the middle one exactly 0 (the action filter's candidate axes)."""
    half = n // 2
    return (np.arange(n) - half) / max(half, 1) * window
