"""The one checkpoint format of every trainer: a pytree's leaves and a JSON head in one ``.npz``, written atomically,
each leaf CRC-checked when read back.

The head holds the format, the run's identity (``run.RunSpec.identity``: the fields a resume must share), the
counter the state has reached (iterations, evaluations) and the trainer's extras (its own figures, JSON). Leaves are
named by their tree path, so a state of another structure is refused by name, not mis-read.
"""

from __future__ import annotations

import json
import pathlib
import zlib

import numpy as np

from fallmace.infra.storage import atomic_write

FORMAT = "fallmace-checkpoint-2"
FORMAT_1 = "fallmace-checkpoint-1"
"""The format before leaf CRCs and counters (train.py's and fallmace finetune's checkpoints until 2026-12): still read."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, corrupt, or from another configuration."""


class CorruptCheckpoint(CheckpointError):
    """A checkpoint file that cannot be read (truncated, damaged, not a checkpoint)."""


def leaves(tree) -> dict[str, np.ndarray]:
    """The leaves of a pytree as numpy arrays, keyed by their tree path (``jax.tree_util.keystr``)."""
    import jax

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in flat}


def _crc(a: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(a).tobytes())


def save_checkpoint(path: pathlib.Path, state, identity: dict, counter: int, extra: dict | None = None) -> None:
    """Write ``state`` (any pytree), the run's ``identity``, the ``counter`` it has reached and ``extra`` (JSON)
    atomically into ``path``."""
    named = leaves(state)
    meta = {"format": FORMAT, "identity": identity, "counter": int(counter), "extra": extra or {},
            "names": list(named), "crc32": [_crc(v) for v in named.values()]}

    def write(f):
        np.savez(f, __meta__=np.asarray(json.dumps(meta, sort_keys=True, default=str)),
                 **{f"leaf{i}": v for i, v in enumerate(named.values())})

    atomic_write(path, write)


def _read(path: pathlib.Path, with_leaves: bool) -> tuple[dict, list[np.ndarray]]:
    """(head, leaves or []) of a checkpoint file, its format checked (a ``FORMAT_1`` head in this format's keys);
    ``CorruptCheckpoint`` for a file that is missing, truncated, damaged or of a foreign or earlier format."""
    path = pathlib.Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "__meta__" not in z.files:
                raise CorruptCheckpoint(f"checkpoint {path} is of an earlier version's format (no head); it cannot be "
                                        f"resumed, but the run's exports still load")
            meta = json.loads(str(z["__meta__"]))
            arrays = [z[f"leaf{i}"] for i in range(len(meta["names"]))] if with_leaves else []
    except CorruptCheckpoint:
        raise
    except Exception as e:  # noqa: BLE001 - a missing, truncated or foreign file is refused alike
        raise CorruptCheckpoint(f"checkpoint {path} is unreadable or corrupt ({type(e).__name__}: {e})") from None
    if meta.get("format") == FORMAT_1:  # the same layout without CRCs and counter; its identity was "config"
        meta = meta | {"identity": meta.get("config", {}), "counter": None}
    elif meta.get("format") != FORMAT:
        raise CorruptCheckpoint(f"checkpoint {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta, arrays


def read_head(path: pathlib.Path) -> dict:
    """The JSON head of a checkpoint alone (format, identity, counter, extra, leaf names), its leaves not read."""
    return _read(path, with_leaves=False)[0]


def read_checkpoint(path: pathlib.Path) -> tuple[dict, list[np.ndarray]]:
    """(head, leaves) of a checkpoint file, every leaf's CRC checked; ``CorruptCheckpoint`` for a file that is
    missing, truncated, damaged, of a foreign format, or of a format no longer read (saying which)."""
    meta, arrays = _read(path, with_leaves=True)
    if meta["format"] == FORMAT:
        for name, a, want in zip(meta["names"], arrays, meta["crc32"]):
            if _crc(a) != want:
                raise CorruptCheckpoint(f"checkpoint {path}: leaf {name} fails its CRC check (the file is damaged)")
    return meta, arrays


def differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The dotted keys in which two nested dicts differ."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += differences(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(prefix + k)
    return out


def check_identity(path: pathlib.Path, head: dict, identity: dict, normalize=None) -> None:
    """Refuse (``CheckpointError``, naming the fields) a checkpoint head whose identity differs from ``identity``
    (``normalize`` maps the stored identity first, e.g. an older one's later fields dropped at their defaults)."""
    theirs = head["identity"] if normalize is None else normalize(head["identity"])
    mine = json.loads(json.dumps(identity, default=str))
    if mine != theirs:
        raise CheckpointError(f"checkpoint {path} was written with another configuration (differs in: "
                              f"{', '.join(differences(mine, theirs))})")


def restore(path: pathlib.Path, head: dict, arrays: list[np.ndarray], template) -> tuple[object, int | None, dict]:
    """(state, counter, extra) of a read checkpoint (``read_checkpoint``), its leaves in the structure of
    ``template`` (a pytree of arrays of the same shapes and dtypes) as numpy arrays; one of another structure is
    refused."""
    import jax

    expected = leaves(template)
    if list(expected) != head["names"]:
        raise CheckpointError(f"checkpoint {path} does not match this training state's structure")
    for (name, want), got in zip(expected.items(), arrays):
        if want.shape != got.shape or want.dtype != got.dtype:
            raise CheckpointError(f"checkpoint {path}: {name} is {got.dtype}{list(got.shape)}, "
                                  f"expected {want.dtype}{list(want.shape)}")
    # numpy leaves, exactly as saved (a float64 leaf stays float64 where JAX would make it float32): a resumed
    # search that computes on the host goes on as the uninterrupted one did; jitted steps take them as they come.
    state = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), list(arrays))
    return state, head["counter"], head["extra"]


def load_checkpoint(path: pathlib.Path, template, identity: dict | None, normalize=None) -> tuple[object, int | None, dict]:
    """``read_checkpoint``, ``check_identity`` (None skips it) and ``restore`` of one file."""
    head, arrays = read_checkpoint(path)
    if identity is not None:
        check_identity(path, head, identity, normalize)
    return restore(path, head, arrays, template)
