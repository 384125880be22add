"""A trained policy against the DP planner on the same initial states: plans, falls, summary, sweeps, timings.

Both methods are scored the same way: their contact plans (parts and actions,
``-1`` after the end) are replayed by ``fall.simulate_fall``, so every figure
comes from the same simulator and any row of the per-case CSV can be replayed.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
import time
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

from fallmace import dp, learner, mace
from fallmace.abstract import Action, FallModel, FallState
from fallmace.fall import FallResult, simulate_fall
from fallmace.planner import Planner

METHODS = ("policy", "dp")
STATE_FIELDS = learner.STATE_FIELDS


@dataclasses.dataclass(frozen=True)
class MethodFalls:
    """One method's falls over a (B,) batch, as numpy arrays."""

    parts: np.ndarray
    """(B, K) int planned/taken body parts; -1 after the plan's end."""
    actions: np.ndarray
    """(B, K, 3) actions (theta2 rad, delta s, rdot m/s); zeros after the end."""
    fall: FallResult
    """The replayed falls (per-contact impulses with leading axis K)."""

    @property
    def max_impulse(self) -> np.ndarray:
        return np.asarray(self.fall.max_impulse)

    @property
    def min_reward(self) -> np.ndarray:
        return np.asarray(self.fall.min_reward)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _policy_plan(net, model, params, depth, state):
    out, _, _ = learner.policy_fall(net, model, params, state, depth)
    parts = jnp.where(out["valid"], out["part"], -1)
    return parts.T, jnp.swapaxes(out["action"], 0, 1)


@jax.jit
def _replay(model, state, parts, actions):
    return simulate_fall(model, state, jnp.asarray(parts).T, Action.from_array(jnp.swapaxes(actions, 0, 1)))


def replay(model: FallModel, state: FallState, parts: np.ndarray, actions: np.ndarray) -> FallResult:
    """Replay batch-major plans ((B, K) parts, (B, K, 3) actions) in the abstract simulator."""
    return jax.tree.map(np.asarray, _replay(model, jax.tree.map(jnp.asarray, state), jnp.asarray(parts, jnp.int32),
                                            jnp.asarray(actions, jnp.float32)))


def policy_falls(net: mace.MACE, model: FallModel, params, state: FallState, depth: int) -> MethodFalls:
    """The greedy policy's closed-loop falls, recorded as plans and replayed."""
    parts, actions = (np.asarray(x) for x in _policy_plan(net, model, params, depth, jax.tree.map(jnp.asarray, state)))
    actions = np.where(parts[..., None] >= 0, actions, 0.0).astype(np.float32)
    return MethodFalls(parts=parts, actions=actions, fall=replay(model, state, parts, actions))


def dp_falls(planner: Planner, state: FallState, depth: int) -> MethodFalls:
    """The DP planner's plans (padded to ``depth`` contacts) and their replayed falls."""
    plan = planner.plan(state)
    parts = np.full((len(plan.parts), depth), -1, np.int32)
    actions = np.zeros((len(plan.parts), depth, 3), np.float32)
    k = plan.parts.shape[1]
    parts[:, :k] = plan.parts
    actions[:, :k] = np.stack([plan.actions.theta2, plan.actions.delta, plan.actions.rdot], -1)
    return MethodFalls(parts=parts, actions=actions, fall=replay(planner.model, state, parts, actions))


def sequences(part_names, falls: MethodFalls) -> list[str]:
    """Each fall's contact sequence: the stoppers that landed, then 'torso' if it ended lying flat;
    '(stopped)' for a fall that stopped before any contact."""
    landed = np.asarray(falls.fall.landed).T
    failed = np.asarray(falls.fall.failed)
    out = []
    for i in range(len(falls.parts)):
        seq = [part_names[p] for p, ok in zip(falls.parts[i], landed[i]) if ok]
        if failed[i]:
            seq.append("torso")
        out.append(" > ".join(seq) if seq else "(stopped)")
    return out


def summarize(part_names, policy: MethodFalls, dp_: MethodFalls) -> dict:
    """The comparison's figures: means, win rate (strictly higher minimal reward), wins with another sequence."""
    pr, dr = policy.min_reward, dp_.min_reward
    wins = pr > dr + 1e-6
    other = np.array([a != b for a, b in zip(sequences(part_names, policy), sequences(part_names, dp_))])
    return {"n_cases": int(len(pr)), "policy_mean_reward": float(pr.mean()), "dp_mean_reward": float(dr.mean()),
            "policy_mean_max_impulse": float(policy.max_impulse.mean()), "dp_mean_max_impulse": float(dp_.max_impulse.mean()),
            "policy_win_rate": float(wins.mean()), "different_sequence_wins": int((wins & other).sum()),
            "ties": float(np.mean(np.abs(pr - dr) <= 1e-6))}


def most_frequent(items: list[str]) -> tuple[str, float]:
    """The most frequent item and its share."""
    item, n = Counter(items).most_common(1)[0]
    return item, n / len(items)


# ----------------------------------------------------------------------------- timings


def median_time(fn, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls after one warm-up (compilation) call."""
    jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def query_times(net, model, params, planner: Planner, state: FallState, repeats: int) -> dict:
    """Median seconds of one single-state decision: the policy's forward pass, selection and filter; the DP's
    first-level search (tables built). ``state`` is one state (batch shape (1,))."""
    s = jax.tree.map(jnp.asarray, state)
    act = jax.jit(lambda p, x: mace.act(net, model, p, x)[:2])
    search = jax.jit(lambda x: dp.search(planner.model, planner.tables, x, planner.succ_lists[x.c1], planner.config))
    policy_s = median_time(lambda: act(params, s), repeats)
    dp_s = median_time(lambda: search(s), repeats)
    return {"policy_query_s": policy_s, "dp_query_s": dp_s, "speedup": dp_s / policy_s}
