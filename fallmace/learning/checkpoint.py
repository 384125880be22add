"""Checkpoints (the whole training state, atomic) and the deployment export (numpy-only policy)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import numpy as np

from fallmace.config import drop_fields
from fallmace.infra.export_format import EXPORT_FORMAT, export_writer, read_export
from fallmace.infra.storage import atomic_write

FORMAT = "fallmace-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, corrupt, or from another configuration."""


class CorruptCheckpoint(CheckpointError):
    """A checkpoint file that cannot be read (truncated, damaged, not a checkpoint)."""


def _leaves(tree) -> dict[str, np.ndarray]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


def save_checkpoint(path: pathlib.Path, state, config: dict, extra: dict | None = None) -> None:
    """Write the training state and its config atomically (``.npz``; leaves named by their tree path)."""
    leaves = _leaves(state)
    meta = {"format": FORMAT, "config": config, "extra": extra or {}, "names": list(leaves)}

    def write(f):
        np.savez(f, __meta__=np.asarray(json.dumps(meta, sort_keys=True, default=str)),
                 **{f"leaf{i}": v for i, v in enumerate(leaves.values())})

    atomic_write(path, write)


def load_checkpoint(path: pathlib.Path, template, config: dict, ignore: tuple[str, ...] = ()) -> tuple[object, dict]:
    """Read a checkpoint into the structure of ``template``; refuse a corrupt or mismatched one.

    ``config`` must equal the checkpoint's, except the keys in ``ignore`` (dotted for nested ones: "learner.iterations").
    Returns (state, extra).
    """
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"]))
            arrays = [z[f"leaf{i}"] for i in range(len(meta["names"]))]
    except Exception as e:
        raise CorruptCheckpoint(f"checkpoint {path} is unreadable or corrupt ({type(e).__name__}: {e})") from None
    if meta.get("format") != FORMAT:
        raise CorruptCheckpoint(f"checkpoint {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    mine, theirs = drop_fields(config, ignore), drop_fields(meta["config"], ignore)
    if json.loads(json.dumps(mine, default=str)) != theirs:
        diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
        raise CheckpointError(f"checkpoint {path} was written with another configuration (differs in: {', '.join(diff)})")
    expected = _leaves(template)
    if list(expected) != meta["names"]:
        raise CheckpointError(f"checkpoint {path} does not match this training state's structure")
    for (name, want), got in zip(expected.items(), arrays):
        if want.shape != got.shape or want.dtype != got.dtype:
            raise CheckpointError(f"checkpoint {path}: {name} is {got.dtype}{list(got.shape)}, "
                                  f"expected {want.dtype}{list(want.shape)}")
    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in arrays]), meta["extra"]


def export_policy(path: pathlib.Path, params: dict, spec, model, net) -> None:
    """Everything the numpy policy (``fallmace.deploy.policy``) needs, in one ``.npz``."""
    arrays = {f"critic{k}": v for k, v in _leaves(params["critic"]).items()}
    arrays |= {f"actor{k}": v for k, v in _leaves(params["actor"]).items()}
    meta = {
        "format": EXPORT_FORMAT, "robot": spec.name, "parts": list(spec.part_names), "n_experts": net.n_experts,
        "features": net.features.as_dict(),
        "delta_range": [float(model.delta_min), float(model.delta_max)], "rdot_max": float(model.rdot_max),
        "layers": {"critic": ["shared", "hidden", "out"], "actor": ["hidden0", "hidden1", "hidden2", "out"]},
        "model": {"mass": float(model.mass), "inertia": float(model.inertia), "gravity": float(model.gravity),
                  "dt": model.dt, "integrator": model.integrator, "n_substeps": model.n_substeps,
                  "reach_rate": float(model.reach_rate), "min_rod_length": float(model.min_rod_length)},
        "action_filter": dataclasses.asdict(net.action_filter),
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
