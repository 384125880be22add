"""``eval.py``'s work on a loaded run: read or draw the states, evaluate both methods, write the per-case CSV, the sweep,
the 2017 cases."""

from __future__ import annotations

import csv
import pathlib
import tempfile
import time

import jax
import numpy as np

from fallmace.evaluation import compare as evaluation
from fallmace.experiment import TrainedRun
from fallmace.infra.state_domain import InputError, InputTypeError, check_fields
from fallmace.model.abstract import FallState
from fallmace.model.fall import STATE_FIELDS, PlannedFalls
from fallmace.model.initial import push_to_dtheta1, robot_cases
from fallmace.model.robot import RobotSpec
from fallmace.planning.planner import load_planner


def read_states(path: str | pathlib.Path, spec: RobotSpec) -> FallState:
    """Initial states from an ``.npz`` (one row per case; see eval.py's description); refused with the reason
    (an ``InputError`` naming the field where a field is at fault)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ValueError(f"--states {path}: no such file")
    with open(path, "rb") as f:
        start = f.read(512)
    head = start[:4]
    if head != b"PK\x03\x04":  # every .npz is a zip archive
        kind = ("a single .npy array" if head == b"\x93NUM" else "an empty file" if not head
                else "a text file" if _is_text(start) else "another kind of file")
        raise ValueError(f"--states {path}: not an .npz archive (it is {kind}); write one named array per field with "
                         "numpy.savez(path, c1=..., theta1=..., dtheta1=..., r1=...)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
        raise ValueError(f"--states {path}: not a readable .npz ({type(e).__name__}: {e})") from e
    raw = [k for k, v in data.items() if not isinstance(v, np.ndarray)]
    if raw:  # numpy hands back the bytes of a zip member that is no .npy array
        raise ValueError(f"--states {path}: not a readable .npz (member(s) {', '.join(raw)} are not .npy arrays)")
    if "c1" in data and data["c1"].dtype.kind in "US":
        raise InputTypeError(f"--states {path}: c1 holds strings; give part indices in c1, or the part names in c1_name "
                             f"(known: {', '.join(spec.part_names)})")
    if "c1" not in data and "c1_name" in data:
        try:
            data["c1"] = np.array([spec.part_index(str(n)) for n in np.atleast_1d(data["c1_name"])])
        except Exception as e:  # noqa: BLE001
            raise ValueError(f"--states {path}: c1_name: {e}") from e
    missing = [f for f in ("c1", "theta1", "dtheta1", "r1") if f not in data]
    if missing:
        raise ValueError(f"--states {path}: missing field(s) {', '.join(missing)}; expected 1-D arrays c1 (or c1_name), "
                         "theta1, dtheta1, r1 and optionally dr1, t")
    given = [f for f in STATE_FIELDS if f in data]
    for f in given:  # each field on its own first, so that a malformed one is the one named
        v = np.asarray(data[f])
        if v.ndim != 1:
            raise InputError(f"--states {path}: {f} must be a 1-D array (one row per state); got shape {v.shape}")
        if len(v) == 0:
            raise InputError(f"--states {path}: {f} is empty; the file must hold at least one state")
    n = len(data["theta1"])
    for f in given:
        if len(data[f]) != n:
            raise InputError(f"--states {path}: {f} has {len(data[f])} rows, theta1 {n}; every field needs one row per state")
    for f in STATE_FIELDS:
        data.setdefault(f, np.zeros(n))
    check_fields({f: data[f] for f in STATE_FIELDS}, len(spec.parts), f"--states {path}: ", spec.part_names)
    state = FallState(c1=np.asarray(data["c1"]), **{f: np.asarray(data[f], np.float32) for f in STATE_FIELDS[1:]})
    return state.replace(c1=state.c1.astype(np.int32))


def _is_text(start: bytes) -> bool:
    try:
        text = start.decode("utf-8")
    except UnicodeDecodeError:
        return False
    return all(c.isprintable() or c in "\n\r\t" for c in text)


def outside_domain(state: FallState, r_range: tuple[float, float]) -> list[str]:
    """Warnings, each with a count, for states the model accepts but has no fall to plan for: dtheta1 <= 0 (already
    rotating back: both methods score a stop, impulse 0) and r1 outside ``r_range``, the rod lengths (m) the robot's
    kinematic tables cover (no stopper can land from far outside)."""
    w, r = np.asarray(state.dtheta1), np.asarray(state.r1)
    n, lo, hi = len(w), *r_range
    out = []
    if (k := int(np.sum(w <= 0))) > 0:
        out.append(f"{k} of {n} states have dtheta1 <= 0: the fall is already over (the body rotates back), so both "
                   "methods score them a stop with impulse 0 (reward 1)")
    if (k := int(np.sum((r < lo) | (r > hi)))) > 0:
        out.append(f"{k} of {n} states have r1 outside the robot's range [{lo:.3g}, {hi:.3g}] m (the rod lengths its "
                   "kinematic tables cover): a stopper lands only where the rod is back in range at impact")
    return out


def paper_case_states(spec: RobotSpec) -> tuple[list[dict], FallState]:
    """The three 2017 cases as initial states (the push estimate of docs/model.md)."""
    rows, states = [], []
    for stance, force in robot_cases(spec):
        s = spec.stances[spec.stance_index(stance)]
        w = push_to_dtheta1(spec, stance, force)
        rows.append({"stance": stance, "push_N": force, "dtheta1": w})
        states.append((s.contact, s.theta1, w, s.r1))
    a = np.asarray(states)
    z = np.zeros(len(a), np.float32)
    return rows, FallState(c1=a[:, 0].astype(np.int32), theta1=a[:, 1].astype(np.float32), dtheta1=a[:, 2].astype(np.float32),
                           r1=a[:, 3].astype(np.float32), dr1=z, t=z)


def sweep_states(run: TrainedRun, dtheta1: tuple[float, ...], n: int, seed: int) -> tuple[list[tuple[str, float]], FallState]:
    """n states per (stance, dtheta1) cell: the stance's N0 spread in theta1 and r1, the angular velocity fixed.

    Returns the cells (stance name, dtheta1) and one (cells x n,) batch, cell-major.
    """
    k_theta, k_r = jax.random.split(jax.random.key(seed))
    shape = (len(run.experiment.spec.stances), len(dtheta1), n)
    st = run.experiment.spec.stances
    col = lambda xs: np.asarray(xs, np.float32)[:, None, None]  # noqa: E731
    theta1 = col([s.theta1 for s in st]) + float(run.experiment.start.theta1_std) * np.asarray(jax.random.normal(k_theta, shape))
    r1 = col([s.r1 for s in st]) + float(run.experiment.start.r1_std) * np.asarray(jax.random.normal(k_r, shape))
    c1 = np.broadcast_to(np.asarray([s.contact for s in st], np.int32)[:, None, None], shape)
    w = np.broadcast_to(np.asarray(dtheta1, np.float32)[None, :, None], shape)
    z = np.zeros(shape, np.float32)
    flat = lambda x: np.ascontiguousarray(x).reshape(-1)  # noqa: E731
    cells = [(s.name, float(v)) for s in st for v in dtheta1]
    return cells, FallState(c1=flat(c1), theta1=flat(theta1).astype(np.float32), dtheta1=flat(w), r1=flat(r1).astype(np.float32),
                            dr1=flat(z), t=flat(z))


# ----------------------------------------------------------------------------- the evaluation


def contact_text(part_names, falls: PlannedFalls, i: int) -> str:
    """One fall's landed contacts with their impulses (N s), e.g. 'r_toe 0.21 > hands 0.35 > torso 1.90'."""
    f = falls.fall
    items = [f"{part_names[p]} {float(f.impulses[k, i]):.3f}" for k, p in enumerate(falls.parts[:, i]) if f.landed[k, i]]
    if f.failed[i]:  # the torso's impulse: an infeasible or failed phase's, or the fall's end with no stopper
        torso = max([float(f.terminal_impulse[i])] + [float(f.impulses[k, i]) for k in range(falls.parts.shape[0])
                                                     if f.taken[k, i] and not f.landed[k, i]])
        items.append(f"torso {torso:.3f}")
    return " > ".join(items) if items else "(stopped)"


def write_cases(path: pathlib.Path, part_names, states: FallState, falls: dict[str, PlannedFalls]) -> None:
    """Per-case CSV: the initial state, then per method every taken contact's part, action and impulse."""
    depth, n = falls["policy"].parts.shape
    head = ["case", "c1", *STATE_FIELDS[1:]]
    for m in evaluation.METHODS:
        head += [f"{m}_sequence"]
        for k in range(depth):
            head += [f"{m}_part{k}", f"{m}_theta2_{k}", f"{m}_delta_{k}", f"{m}_rdot_{k}", f"{m}_impulse_{k}"]
        head += [f"{m}_terminal_impulse", f"{m}_max_impulse", f"{m}_min_reward"]
    seqs = {m: evaluation.sequences(part_names, falls[m]) for m in evaluation.METHODS}
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for i in range(n):
            row = [i, part_names[int(states.c1[i])],
                   *(f"{float(getattr(states, f)[i]):.9g}" for f in STATE_FIELDS[1:])]
            for m in evaluation.METHODS:
                mf = falls[m]
                row.append(seqs[m][i])
                for k in range(depth):
                    p = int(mf.parts[k, i])
                    a = mf.actions[k, i]
                    row += [part_names[p] if p >= 0 else "", *(f"{float(x):.9g}" for x in a),
                            f"{float(mf.fall.impulses[k, i]):.9g}"]
                row += [f"{float(mf.fall.terminal_impulse[i]):.9g}", f"{float(mf.max_impulse[i]):.9g}",
                        f"{float(mf.min_reward[i]):.9g}"]
            w.writerow(row)


def read_cases(path: pathlib.Path, part_names) -> tuple[FallState, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Read a per-case CSV back: the states and, per method, the plans as time-major records (parts (K, B),
    actions (K, B, 3), as ``fall.replay`` takes them) and the max impulse (B,)."""
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    depth = sum(1 for k in rows[0] if k.startswith("policy_part"))
    col = lambda name, dtype=np.float32: np.asarray([r[name] for r in rows], dtype)  # noqa: E731
    index = {n: i for i, n in enumerate(part_names)}
    states = FallState(c1=np.asarray([index[r["c1"]] for r in rows], np.int32),
                       **{f: col(f) for f in STATE_FIELDS[1:]})
    plans = {}
    for m in evaluation.METHODS:
        parts = np.asarray([[index[r[f"{m}_part{k}"]] if r[f"{m}_part{k}"] else -1 for k in range(depth)] for r in rows],
                           np.int32)
        actions = np.stack([np.stack([col(f"{m}_{a}_{k}") for a in ("theta2", "delta", "rdot")], -1) for k in range(depth)], 1)
        plans[m] = (parts.T, np.swapaxes(actions, 0, 1), col(f"{m}_max_impulse"))
    return states, plans


def _stats(falls: PlannedFalls, names, idx) -> dict:
    seq = evaluation.sequences(names, falls)
    top, share = evaluation.most_frequent([seq[i] for i in idx])
    return {"mean_max_impulse": float(falls.max_impulse[idx].mean()), "mean_reward": float(falls.min_reward[idx].mean()),
            "top_sequence": top, "top_share": share}


def sweep(run: TrainedRun, dtheta1: tuple[float, ...], n: int, seed: int) -> list[dict]:
    """Per (stance, dtheta1) cell: both methods' mean max impulse and reward, and most frequent contact sequence."""
    cells, states = sweep_states(run, dtheta1, n, seed)
    falls = evaluation.evaluate_both(run.experiment, run.params, states)
    rows = []
    for c, (stance, w) in enumerate(cells):
        idx = np.arange(c * n, (c + 1) * n)
        row = {"stance": stance, "dtheta1": w, "push_N_estimate": w / push_to_dtheta1(run.experiment.spec, stance, 1.0), "n": n}
        for m in evaluation.METHODS:
            row |= {f"{m}_{k}": v for k, v in _stats(falls[m], run.experiment.spec.part_names, idx).items()}
        rows.append(row)
    return rows


def strategies(run: TrainedRun, measured: list[dict] | None = None) -> list[dict]:
    """The three 2017 cases: each method's contact sequence with per-contact impulses and max impulse.

    The initial states come from the push estimate of docs/model.md, or from ``measured`` (the full-body push
    mapping: rows with stance, push_N, theta1, dtheta1, r1, dr1) where given.
    """
    rows, states = paper_case_states(run.experiment.spec)
    if measured is not None:
        by_case = {(m["stance"], m["push_N"]): m for m in measured}
        ms = [by_case[(r["stance"], r["push_N"])] for r in rows]
        states = states.replace(theta1=np.asarray([m["theta1"] for m in ms], np.float32),
                                dtheta1=np.asarray([m["dtheta1"] for m in ms], np.float32),
                                r1=np.asarray([m["r1"] for m in ms], np.float32),
                                dr1=np.asarray([m["dr1"] for m in ms], np.float32), t=np.full(len(ms), 0.1, np.float32))
        rows = [r | {"dtheta1": m["dtheta1"], "initial_state": "measured (full body)"} for r, m in zip(rows, ms)]
    else:
        rows = [r | {"initial_state": "push formula"} for r in rows]
    falls = evaluation.evaluate_both(run.experiment, run.params, states)
    out = []
    for i, r in enumerate(rows):
        for m in evaluation.METHODS:
            out.append(r | {"method": m, "contacts": contact_text(run.experiment.spec.part_names, falls[m], i),
                            "max_impulse": float(falls[m].max_impulse[i])})
    return out


def dp_tables_seconds(run: TrainedRun) -> float:
    """Seconds to build the run's DP value tables from scratch (an empty cache; compilation included)."""
    exp = run.experiment
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        load_planner(exp.model, exp.tables, exp.config.dp, tmp, name=exp.spec.name)
        return time.perf_counter() - t0


def write_csv(path: pathlib.Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
