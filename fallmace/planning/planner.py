"""A ready DP planner for a robot: value tables built once per robot and resolution, cached on disk."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.config import DPConfig
from fallmace.infra.storage import atomic_savez, cache_root, read_cache
from fallmace.model.abstract import Action, FallModel, FallState
from fallmace.model.fall import FallResult, PlannedFalls, record, replay, transitions, tuples
from fallmace.model.feasibility import KinematicTables
from fallmace.planning import dp

CACHE_VERSION = 2


@dataclasses.dataclass(frozen=True)
class Planner:
    """The model, its value tables and the contact graph's successor lists."""

    model: FallModel
    tables: dp.ValueTables
    succ_lists: jax.Array
    config: DPConfig
    depth: int
    """Contacts per plan: the longest path of the contact graph."""
    from_cache: bool = False
    mesh: object = None
    """The ``jax.sharding.Mesh`` plans are sharded over (None: all of this process's devices)."""

    def plan(self, state: FallState) -> dp.Plan:
        """Plan a (B,) batch of states: at each contact a first-level search from the simulated state.

        Contact by contact, only the falls still going are searched (compacted on
        the host), since a batch's search lasts as long as its slowest fall.
        """
        s = jax.tree.map(np.asarray, state)
        n = len(s.theta1)
        parts = np.full((n, self.depth), -1, np.int32)
        actions = np.zeros((n, self.depth, 3), np.float32)
        kinds = np.full((n, self.depth), -1, np.int32)
        first_value = np.zeros(n, np.float32)
        going = np.ones(n, bool)
        for level in range(self.depth):
            idx = np.flatnonzero(going)
            if len(idx) == 0:
                break
            sub = jax.tree.map(lambda x: x[idx], s)
            res, nxt, tr = dp.map_batches(
                lambda c: dp.search_and_step(self.model, self.tables, c, self.succ_lists, self.config),
                sub, self.config.batch, self.mesh)
            if level == 0:
                first_value[idx] = res.value
            lands = res.kind != dp.NO_STOPPER
            kinds[idx, level] = res.kind
            parts[idx[lands], level] = res.part[lands]
            actions[idx[lands], level] = np.stack([res.action.theta2, res.action.delta, res.action.rdot], -1)[lands]
            s = jax.tree.map(lambda x, y: _set(x, idx, y), s, nxt)
            going[idx] = lands & ~tr.done
        a = np.swapaxes(actions, 0, 1)  # time-major, as every record
        return dp.Plan(parts=parts.T, actions=Action(a[..., 0], a[..., 1], a[..., 2]), kinds=kinds.T, search_values=first_value)

    def replay(self, state: FallState, plan: dp.Plan) -> FallResult:
        """Score plans in the simulator: the fall each plan gives, with its per-contact impulses (numpy)."""
        return replay(self.model, state, plan.parts, plan_actions(plan))

    def falls(self, state: FallState, depth: int | None = None) -> PlannedFalls:
        """The DP's falls from a (B,) batch of states: its plans (padded to ``depth`` contacts) and their replay."""
        plan = self.plan(state)
        return record(self.model, state, plan.parts, plan_actions(plan), depth)


def plan_actions(plan: dp.Plan) -> np.ndarray:
    """(K, B, 3) the plan's actions as (theta2, delta, rdot) rows."""
    return np.stack([np.asarray(plan.actions.theta2), np.asarray(plan.actions.delta), np.asarray(plan.actions.rdot)], -1)


def _set(x: np.ndarray, idx: np.ndarray, values: np.ndarray) -> np.ndarray:
    x = x.copy()
    x[idx] = values
    return x


def model_fingerprint(model: FallModel) -> str:
    """A hash of every number of the abstract model (leaves and static fields): tables are cached against it."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(model)[0]:
        x = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{x.dtype}:{x.shape}".encode())
        h.update(np.ascontiguousarray(x).tobytes())
    h.update(f"{model.dt}:{model.integrator}:{model.n_substeps}".encode())
    return h.hexdigest()


def tables_key(model: FallModel, kin: KinematicTables, config: DPConfig) -> str:
    """The value tables' cache key: the model's own numbers (not a config beside it), the table axes, the DP grid."""
    grid = {k: v for k, v in dataclasses.asdict(config).items() if k != "batch"}
    payload = json.dumps({"kinematic": kin.key, "model": model_fingerprint(model), "dp": grid, "version": CACHE_VERSION},
                         sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()


def load_planner(model: FallModel, kin: KinematicTables, config: DPConfig = DPConfig(), cache_dir=None, progress=None,
                 name: str = "robot", mesh=None) -> Planner:
    """The planner of a model (its contact graph is ``model.successors``): value tables from the cache when the key
    matches, else built (sharded over ``mesh``, default all of this process's devices) and cached."""
    successors = np.asarray(model.successors, bool)
    if dp.topological_order(successors) is None:
        raise ValueError("the contact graph has a cycle; the DP needs an acyclic graph")
    key = tables_key(model, kin, config)
    path = pathlib.Path(cache_dir or cache_root()) / f"{name}-dp-{key[:16]}.npz"
    r_lo, r_hi = kin.config.r_min, kin.config.r_max
    terminal = ~successors.any(1)
    shape = (len(successors), config.n_theta1, config.n_dtheta1, config.n_r1)
    cached = read_cache(path, key, "DP-table")
    from_cache = cached is not None and cached["values"].shape == shape
    if from_cache:
        tables = dp.make_value_tables(cached["values"], terminal, config, r_lo, r_hi)
    else:
        tables = dp.build_value_tables(model, successors, config, r_lo, r_hi, progress, mesh)
        atomic_savez(path, key=np.asarray(key), values=np.asarray(tables.values))
    return Planner(model=model, tables=tables, succ_lists=jnp.asarray(dp.successor_lists(successors)), config=config,
                   depth=dp.longest_path(successors), from_cache=from_cache, mesh=mesh)


def experience(planner: Planner, states: FallState, n_tuples: int | None = None) -> dict[str, np.ndarray]:
    """Transition tuples (s, a, s', r, c, done) of the DP plans from ``states``, replayed in the simulator
    (``fall.tuples`` of ``fall.transitions``; ``fall`` is the index of the initial state). Plans end where no
    feasible stopper exists (the fall goes on with no stopper; no tuple)."""
    out = tuples(transitions(planner.falls(states)))
    if n_tuples is not None:
        out = {k: v[:n_tuples] for k, v in out.items()}
    return out


def save_experience(path: pathlib.Path, tuples: dict[str, np.ndarray], meta: dict) -> None:
    """Write tuples as ``.npz`` (atomically) with ``meta`` as a JSON string under ``meta``."""
    atomic_savez(path, meta=np.asarray(json.dumps(meta, sort_keys=True, default=str)), **tuples)


def load_experience(path: pathlib.Path) -> tuple[dict[str, np.ndarray], dict]:
    """Read ``save_experience``'s file; refuses a file without the expected arrays."""
    needed = {"action", "part", "reward", "done"} | {f"{p}_{f}" for p in ("s", "next")
                                                     for f in ("c1", "theta1", "dtheta1", "r1", "dr1", "t")}
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = needed - set(z.files)
            tuples = {k: z[k] for k in z.files if k != "meta"} if not missing else {}
            meta = json.loads(str(z["meta"])) if "meta" in z.files else {}
    except Exception as e:  # noqa: BLE001 - truncated, damaged or not an npz: refused alike, with the file
        raise ValueError(f"{path}: unreadable or truncated DP experience file ({type(e).__name__}: {e}); delete it "
                         f"and a resume rebuilds it from the run's seed") from None
    if missing:
        raise ValueError(f"{path}: not a DP experience file (missing {', '.join(sorted(missing))})")
    n = len(tuples["reward"])
    bad = [k for k, v in tuples.items() if len(v) != n]
    if bad:
        raise ValueError(f"{path}: arrays {', '.join(bad)} do not have {n} rows")
    return tuples, meta
