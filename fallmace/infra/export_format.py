"""The contract between the trainer's export and the numpy deployment: the format tag and the filter's candidate grid.

Both sides import it; it imports numpy alone, so the deployment stays free of JAX.
"""

from __future__ import annotations

import numpy as np

EXPORT_FORMAT = "fallmace-policy-3"
"""``meta["format"]`` of a ``policy.npz``; a file with another tag is refused (3: the whole input normalisation is saved)."""


def read_export(path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of an ``.npz`` export whose ``__meta__`` entry holds its JSON meta (errors propagate)."""
    import json

    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        arrays = {k: z[k] for k in z.files if k != "__meta__"}
    return arrays, meta


def export_writer(arrays: dict, meta: dict, **json_kw):
    """A ``write(binary_file)`` for ``storage.atomic_write``: ``arrays`` and the JSON ``meta`` as one ``.npz``."""
    import json

    def write(f):
        np.savez(f, __meta__=np.asarray(json.dumps(meta, sort_keys=True, **json_kw)), **arrays)

    return write


def offsets(n: int, window: float) -> np.ndarray:
    """n odd offsets evenly over [-window, window], the middle one exactly 0 (the action filter's candidate axes)."""
    half = n // 2
    return (np.arange(n) - half) / max(half, 1) * window


RESCUE_N_THETA2 = 21
"""theta2 candidates of the fallback's rescue search, evenly over each successor's whole box (both ends included)."""
RESCUE_N_DELTA = 21
"""delta candidates of the rescue search, likewise."""
RESCUE_N_RDOT = 3
"""rdot candidates of the rescue search, evenly over [-rdot_max, rdot_max]."""


def rescue_axis(lo, hi, n: int) -> np.ndarray:
    """(..., n) candidates evenly over [lo, hi] (both included), the rescue search's axes (broadcast lo, hi)."""
    return np.asarray(lo)[..., None] + (np.asarray(hi) - np.asarray(lo))[..., None] * np.linspace(0.0, 1.0, n)
