"""The MACE policy's deployment export (numpy-only policy). Checkpoints are ``fallmace.infra.checkpoint``'s, one
format for every trainer."""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from fallmace.infra.checkpoint import CheckpointError, leaves
from fallmace.infra.export_format import EXPORT_FORMAT, export_writer, read_export
from fallmace.infra.storage import atomic_write


def export_policy(path: pathlib.Path, params: dict, spec, model, net) -> None:
    """Everything the numpy policy (``fallmace.deploy.policy``) needs, in one ``.npz``."""
    arrays = {f"critic{k}": v for k, v in leaves(params["critic"]).items()}
    arrays |= {f"actor{k}": v for k, v in leaves(params["actor"]).items()}
    meta = {
        "format": EXPORT_FORMAT, "robot": spec.name, "parts": list(spec.part_names), "n_experts": net.n_experts,
        "features": net.features.as_dict(),
        "delta_range": [float(model.delta_min), float(model.delta_max)], "rdot_max": float(model.rdot_max),
        "layers": {"critic": ["shared", "hidden", "out"], "actor": ["hidden0", "hidden1", "hidden2", "out"]},
        "model": {"mass": float(model.mass), "inertia": float(model.inertia), "gravity": float(model.gravity),
                  "dt": model.dt, "integrator": model.integrator, "n_substeps": model.n_substeps,
                  "reach_rate": float(model.reach_rate), "min_rod_length": float(model.min_rod_length)},
        "action_filter": dataclasses.asdict(net.action_filter),
        "actor_gain": float(net.actor_gain),
    }
    arrays |= {k: np.asarray(getattr(model, k)) for k in ("successors", "theta2_lo", "theta2_hi", "theta2_hat", "edge_index",
                                                          "occupancy", "table_lo", "table_hi")}
    atomic_write(path, export_writer(arrays, meta))


def load_exported_params(path: pathlib.Path) -> tuple[dict, dict]:
    """The network parameters and meta of a policy export (``export_policy``), as JAX-ready nested dicts."""
    import re

    try:
        arrays, meta = read_export(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
        raise CheckpointError(f"policy export {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
    if meta.get("format") != EXPORT_FORMAT:
        raise CheckpointError(f"{path} is not a policy export of format {EXPORT_FORMAT} (format {meta.get('format')!r})")
    params: dict = {"critic": {}, "actor": {}}
    for name, value in arrays.items():
        head = "critic" if name.startswith("critic[") else "actor" if name.startswith("actor[") else None
        if head is None:
            continue
        node = params[head]
        keys = re.findall(r"\['([^']+)'\]", name[len(head):])
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return params, meta
