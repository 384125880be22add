"""Where the MACE policy loses to the DP on one stance's falls: the first contact's action against the DP's.

For each held-out state of one stance (``initial.one_stance``) both methods plan
their falls (``compare.evaluate_both``). Where both take the same first
stopper, the difference between their falls splits into the first contact's
action and what follows: the *swap* falls run the DP's first contact then the
greedy policy from the state it leaves, and the policy's first contact then
the DP. Beside them: the actor's raw action for the chosen stopper (before the
action filter and the fallback), whether it was feasible, how far the filter
moved it, the critic's value against the reward the policy's fall reached, and
each state's distance in the action box between the policy's and the DP's
first actions (docs/training.md, "Per stance").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.evaluation.compare import evaluate_both
from fallmace.learning import learner, mace
from fallmace.model.abstract import Action, action_box, phase, reward
from fallmace.model.fall import record
from fallmace.model.initial import fixed_states, one_stance


def after_first(falls) -> object:
    """The (B,) states that the first contact of ``falls`` (``PlannedFalls``) leaves."""
    return jax.tree.map(lambda x: np.asarray(x)[1], falls.fall.states)


def joined_impulse(falls, rest) -> np.ndarray:
    """(B,) max impulse (N s) of the first contact of ``falls`` followed by the falls ``rest`` planned from the
    states it leaves (``after_first``); where the first contact ends the fall, that fall's own."""
    tail = np.maximum(np.asarray(rest.fall.impulses).max(0), np.asarray(rest.fall.terminal_impulse))
    return np.where(np.asarray(falls.fall.ends_fall)[0], falls.max_impulse,
                    np.maximum(np.asarray(falls.fall.impulses)[0], tail))


def _mean_where(x: np.ndarray, mask: np.ndarray) -> float:
    return float(x[mask].mean()) if mask.any() else float("nan")


def first_contact_rows(exp, params, states) -> dict:
    """Per state of ``states`` (B,): the figures of the module docstring, as (B,) numpy arrays keyed by name."""
    falls = evaluate_both(exp, params, states)
    pol, dp_ = falls["policy"], falls["dp"]
    part_p, part_d = pol.parts[0], dp_.parts[0]
    a_p, a_d = pol.actions[0], dp_.actions[0]
    s = jax.tree.map(jnp.asarray, states)
    raw_all = np.asarray(mace.actions(exp.net, exp.model, params["actor"], s))  # (B, n, 3)
    v_all = np.asarray(mace.values(exp.net, params["critic"], s))
    b = np.arange(len(part_p))
    chosen = np.clip(part_p, 0, raw_all.shape[1] - 1)
    raw = raw_all[b, chosen]
    _, tr = phase(exp.model, s, jnp.asarray(chosen), Action.from_array(jnp.asarray(raw)))
    lo, hi = (np.asarray(x) for x in action_box(exp.model, s.c1, jnp.asarray(chosen)))
    span = np.maximum(hi - lo, 1e-12)

    # The swaps: one method's first contact, then the other's plan from the state it leaves.
    depth = max(exp.depth - 1, 1)
    dp_then_policy = joined_impulse(dp_, learner.greedy_falls(exp.net, exp.model, params, after_first(dp_), depth))
    policy_then_dp = joined_impulse(pol, exp.planner.falls(after_first(pol), depth))
    over_d, over_p = np.asarray(dp_.fall.ends_fall)[0], np.asarray(pol.fall.ends_fall)[0]
    # One component swapped in the first contact (where it ends both falls, the only one that counts): the policy's
    # action with the DP's rod speed, and the DP's action with the policy's.
    def with_first(falls_, first):
        acts = falls_.actions.copy()
        acts[0] = first
        return np.asarray(record(exp.model, states, falls_.parts, acts).min_reward)

    policy_dp_rdot = with_first(pol, np.concatenate([a_p[:, :2], a_d[:, 2:]], 1))
    dp_policy_rdot = with_first(dp_, np.concatenate([a_d[:, :2], a_p[:, 2:]], 1))
    return {"same_first": part_p == part_d, "policy_part": part_p, "dp_part": part_d,
            "policy_with_dp_rdot_reward": policy_dp_rdot, "dp_with_policy_rdot_reward": dp_policy_rdot,
            "policy_reward": pol.min_reward, "dp_reward": dp_.min_reward,
            "policy_impulse": pol.max_impulse, "dp_impulse": dp_.max_impulse,
            "dp_then_policy_reward": np.asarray(reward(dp_then_policy)),
            "policy_then_dp_reward": np.asarray(reward(policy_then_dp)),
            "first_only": over_p & over_d,
            "policy_action": a_p, "dp_action": a_d, "raw_action": raw,
            "raw_feasible": np.asarray(tr.feasible), "filter_moved": np.abs(a_p[:, :2] - raw[:, :2]).max(1) > 1e-6,
            "filter_distance": np.linalg.norm((a_p[:, :2] - raw[:, :2]) / span[:, :2], axis=1),
            "action_gap": np.abs(a_p - a_d) / span,
            "value": v_all[b, chosen]}


def stance_report(exp, params, n: int, seed: int) -> list[dict]:
    """One row of figures per stance of ``exp``'s robot: ``n`` held-out states of that stance alone (``seed``),
    restricted to the falls where both methods take the same first stopper for the action figures."""
    out = []
    for i, st in enumerate(exp.spec.stances):
        r = first_contact_rows(exp, params, fixed_states(one_stance(exp.start, i), seed, n))
        same = r["same_first"]
        gap = r["action_gap"][same]
        one = same & r["first_only"]  # one contact decides both falls: the swaps of its action's components
        out.append({
            "stance": st.name, "n": n, "same_first_share": float(same.mean()),
            "policy_reward": float(r["policy_reward"].mean()), "dp_reward": float(r["dp_reward"].mean()),
            "reward_ratio": float(r["policy_reward"].mean() / r["dp_reward"].mean()),
            "policy_impulse": float(r["policy_impulse"].mean()), "dp_impulse": float(r["dp_impulse"].mean()),
            "dp_then_policy_reward": float(r["dp_then_policy_reward"].mean()),
            "policy_then_dp_reward": float(r["policy_then_dp_reward"].mean()),
            "first_contact_ends_both": float(r["first_only"].mean()),
            **{k: _mean_where(r[src], one) for k, src in (
                ("one_contact_policy_reward", "policy_reward"), ("one_contact_dp_reward", "dp_reward"),
                ("policy_with_dp_rdot_reward", "policy_with_dp_rdot_reward"),
                ("dp_with_policy_rdot_reward", "dp_with_policy_rdot_reward"))},
            "raw_infeasible_share": float((~r["raw_feasible"][same]).mean()),
            "filter_moved_share": float(r["filter_moved"][same].mean()),
            "filter_distance_mean": float(r["filter_distance"][same].mean()),
            "theta2_gap": float(gap[:, 0].mean()), "delta_gap": float(gap[:, 1].mean()),
            "rdot_gap": float(gap[:, 2].mean()),
            "value_error": float(np.mean(r["value"] - r["policy_reward"])),
            "value_abs_error": float(np.mean(np.abs(r["value"] - r["policy_reward"]))),
        })
    return out
