"""A trained policy against the DP planner on the same initial states: plans, falls, summary, sweeps, timings.

Both methods are scored the same way: their contact plans (parts and actions,
``-1`` after the end) are recorded as ``fall.PlannedFalls`` and replayed by
``fall.replay``, so every figure comes from the same simulator and any row of
the per-case CSV can be replayed. ``train.py``'s summary and ``eval.py``'s are
both ``summarize`` of ``evaluate_both``.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

from fallmace import paper
from fallmace.learning import learner, mace
from fallmace.model.abstract import FallState
from fallmace.model.fall import PlannedFalls, record
from fallmace.model.initial import fixed_states, one_stance
from fallmace.planning import dp
from fallmace.planning.planner import Planner

METHODS = ("policy", "dp")


def evaluate_both(exp, params, states: FallState) -> dict[str, PlannedFalls]:
    """The policy's greedy falls and the DP's falls from the same (B,) states (``exp``: an ``experiment.Experiment``)."""
    return {"policy": learner.greedy_falls(exp.net, exp.model, params, states, exp.depth),
            "dp": exp.planner.falls(states, exp.depth)}


def fallback_falls(exp, params, states: FallState) -> tuple[PlannedFalls, np.ndarray]:
    """The greedy policy with the DP as its fallback, from a (B,) batch of states: each fall's policy plan is
    simulated in the abstract model first; where it ends on the torso, the DP plans that fall, and its plan is run
    where it does not end on the torso (docs/training.md, "The DP fallback"). The DP is queried only for those falls.
    Returns (falls, (B,) bool: the DP's plan was run); a fallback fall ends on the torso only where both do."""
    policy = learner.greedy_falls(exp.net, exp.model, params, states, exp.depth)
    bad = np.flatnonzero(np.asarray(policy.fall.failed))
    use = np.zeros(len(policy.min_reward), bool)
    if len(bad) == 0:
        return policy, use
    dp_ = exp.planner.falls(jax.tree.map(lambda x: np.asarray(x)[bad], states), policy.parts.shape[0])
    safe = ~np.asarray(dp_.fall.failed)  # of the failing falls, those the DP's plan does not end on the torso
    use[bad[safe]] = True
    parts, actions = policy.parts.copy(), policy.actions.copy()
    parts[:, bad[safe]], actions[:, bad[safe]] = dp_.parts[:, safe], dp_.actions[:, safe]
    return record(exp.model, states, parts, actions), use


def sequences(part_names, falls: PlannedFalls) -> list[str]:
    """Each fall's contact sequence: the stoppers that landed, then 'torso' if it ended lying flat;
    '(stopped)' for a fall that stopped before any contact."""
    landed = np.asarray(falls.fall.landed)
    failed = np.asarray(falls.fall.failed)
    out = []
    for i in range(falls.parts.shape[1]):
        seq = [part_names[p] for p, ok in zip(falls.parts[:, i], landed[:, i]) if ok]
        if failed[i]:
            seq.append("torso")
        out.append(" > ".join(seq) if seq else "(stopped)")
    return out


def summarize(part_names, policy: PlannedFalls, dp_: PlannedFalls) -> dict:
    """The comparison's figures: means, win rate (strictly higher minimal reward), wins with another sequence, and
    the tail: the share of falls that end on the torso (lying flat: a failed or infeasible contact, or no stopper
    left), and of those the ones where the other method stops the fall without a torso impact; and the figures of
    the policy with the DP as its fallback (``fallback_falls``: the DP's fall where the policy's ends on the torso and
    the DP's does not, the policy's elsewhere), with the share of falls the DP took over."""
    pr, dr = policy.min_reward, dp_.min_reward
    p_torso, d_torso = np.asarray(policy.fall.failed), np.asarray(dp_.fall.failed)
    use = p_torso & ~d_torso  # where the fallback runs the DP's plan
    wins = pr > dr + 1e-6
    other = np.array([a != b for a, b in zip(sequences(part_names, policy), sequences(part_names, dp_))])
    return {"n_cases": int(len(pr)), "policy_mean_reward": float(pr.mean()), "dp_mean_reward": float(dr.mean()),
            "policy_mean_max_impulse": float(policy.max_impulse.mean()), "dp_mean_max_impulse": float(dp_.max_impulse.mean()),
            "policy_win_rate": float(wins.mean()), "different_sequence_wins": int((wins & other).sum()),
            "ties": float(np.mean(np.abs(pr - dr) <= 1e-6)),
            "policy_torso_rate": float(p_torso.mean()), "dp_torso_rate": float(d_torso.mean()),
            "policy_torso_where_dp_avoids_it": int((p_torso & ~d_torso).sum()),
            "dp_torso_where_policy_avoids_it": int((d_torso & ~p_torso).sum()),
            "fallback_torso_rate": float((p_torso & d_torso).mean()), "fallback_dp_share": float(use.mean()),
            "fallback_mean_reward": float(np.where(use, dr, pr).mean()),
            "fallback_mean_max_impulse": float(np.where(use, dp_.max_impulse, policy.max_impulse).mean())}


def training_summary(exp, result, n: int) -> dict:
    """train.py's summary: ``summarize`` of the first seed's policy against the DP on ``n`` held-out states
    (``paper.TEST_SEED``, eval.py's default), the untrained policy's figures, and with several seeds each seed's
    reward, impulse and win rate with their spread. ``result`` is a ``training.TrainResult``."""
    states = fixed_states(exp.start, paper.TEST_SEED, n)
    falls = evaluate_both(exp, result.seed_params(0), states)
    out = summarize(exp.spec.part_names, falls["policy"], falls["dp"])
    untrained = learner.greedy_falls(exp.net, exp.model, result.seed_params(0, untrained=True), states, exp.depth)
    out |= {"untrained_mean_reward": float(untrained.min_reward.mean()),
            "untrained_mean_max_impulse": float(untrained.max_impulse.mean())}
    if result.seeds > 1:
        dp_r = falls["dp"].min_reward
        each = [falls["policy"]] + [learner.greedy_falls(exp.net, exp.model, result.seed_params(i), states, exp.depth)
                                    for i in range(1, result.seeds)]
        per = np.asarray([float(f.min_reward.mean()) for f in each], np.float64)  # the spread in float64, as JSON reads it
        out["seeds"] = {"seeds": [result.seed + i for i in range(result.seeds)], "policy_mean_reward": [float(v) for v in per],
                        "policy_mean_max_impulse": [float(f.max_impulse.mean()) for f in each],
                        "policy_win_rate": [float(np.mean(f.min_reward > dp_r + 1e-6)) for f in each],
                        "mean": float(per.mean()), "std": float(per.std(ddof=1)),
                        "min": float(per.min()), "max": float(per.max())}
    return out


def stance_tail(exp, params, n: int, seed: int) -> list[dict]:
    """The tail per stance: ``n`` held-out states of each stance alone (``initial.one_stance``, drawn with ``seed``),
    the policy's and the DP's falls, and the share of each that ends on the torso (``summarize``'s rates)."""
    rows = []
    for i, stance in enumerate(exp.spec.stances):
        states = fixed_states(one_stance(exp.start, i), seed, n)
        falls = evaluate_both(exp, params, states)
        s = summarize(exp.spec.part_names, falls["policy"], falls["dp"])
        rows.append({"stance": stance.name, "n_cases": n, **{k: s[k] for k in (
            "policy_torso_rate", "dp_torso_rate", "policy_torso_where_dp_avoids_it", "dp_torso_where_policy_avoids_it",
            "fallback_torso_rate", "policy_mean_reward", "dp_mean_reward", "policy_mean_max_impulse", "dp_mean_max_impulse")}})
    return rows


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
