"""The transfer table: per planned contact of every full-body fall, what the abstract model predicted against what
MJX measured (``body.events``), and its summary per controller and stance.

A planned contact k of a fall is paired with the fall's k-th measured contact (the k-th part to land that moved
the pivot): DP executes its plan open loop, one planned contact per new contact; the policy's query at contact k-1
(or at the fall's onset) prepares contact k. Times are seconds since the push began, impulses N s, the measured
impulse the largest 20 ms window of the whole body from the contact's first touch to the next contact.
"""

from __future__ import annotations

import numpy as np

from fallmace.body.events import MAX_EVENTS

PLANNING = ("dp", "policy", "finetuned")
"""The controllers that predict their contacts."""


def _outcome(ends, stops, feasible) -> str:
    if not feasible:
        return "infeasible"
    return "stops" if stops else ("lies flat" if ends else "goes on")


def transfer_rows(names, stance_names, stance, push, results: dict) -> list[dict]:
    """One row per planned or measured contact of each fall of the planning controllers in ``results``
    ({controller: ``falls.FallSummary`` with its ``log`` and ``prediction``}). ``names``: the body parts' names;
    ``stance_names``: the stances'."""
    rows = []
    for c in PLANNING:
        if c not in results:
            continue
        s = results[c]
        log, pred = s.log, s.prediction
        n_meas = np.asarray(log.n)
        for i in range(len(stance)):
            tumbled = bool(s.tumbled[i])
            for e in range(MAX_EVENTS):
                p_part, m_part = int(pred.part[i, e]), int(log.part[i, e]) if e < n_meas[i] else -1
                if p_part < 0 and m_part < 0:
                    continue
                planned, measured = p_part >= 0, m_part >= 0
                row = {"stance": stance_names[int(stance[i])], "push_N": float(push[i]), "controller": c, "contact": e,
                       "predicted_part": names[p_part] if planned else "", "measured_part": names[m_part] if measured else "",
                       "part_match": planned and measured and p_part == m_part}
                row["predicted_time_s"] = float(pred.time[i, e]) if planned else np.nan
                row["measured_time_s"] = float(log.time[i, e]) if measured else np.nan
                row["time_error_s"] = row["measured_time_s"] - row["predicted_time_s"]
                row["predicted_impulse"] = float(pred.impulse[i, e]) if planned else np.nan
                row["measured_impulse"] = float(log.impulse[i, e]) if measured else np.nan
                for f in ("theta1", "dtheta1", "r1"):
                    row[f"predicted_{f}"] = float(getattr(pred.after, f)[i, e]) if planned else np.nan
                    settled = measured and int(log.settled.c1[i, e]) >= 0
                    row[f"measured_{f}"] = float(getattr(log.settled, f)[i, e]) if settled else np.nan
                row["measured_dtheta1_at_touch"] = float(log.at_touch.dtheta1[i, e]) if measured else np.nan
                row["predicted_end"] = _outcome(bool(pred.ends[i, e]), bool(pred.stops[i, e]), bool(pred.feasible[i, e])) \
                    if planned else ""
                later = n_meas[i] > e + 1
                row["measured_end"] = ("tumbled" if tumbled else "goes on" if later else "stops") if measured else "missed"
                row["stopped_as_predicted"] = bool(planned and pred.stops[i, e] and measured and not later and not tumbled)
                rows.append(row)
    return rows


def _mean(xs) -> float:
    xs = [x for x in xs if np.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def transfer_summary(rows: list[dict]) -> dict:
    """Per controller and stance (and "all"): the share of planned contacts whose part landed as planned, the mean
    time error (s), the measured/predicted impulse ratio, the mean error of the settled dtheta1 (rad/s), and of the
    contacts where the model said the fall stops, the share where it did."""
    out = {}
    for c in PLANNING:
        sub_c = [r for r in rows if r["controller"] == c]
        if not sub_c:
            continue
        out[c] = {}
        for st in list(dict.fromkeys(r["stance"] for r in sub_c)) + ["all"]:
            sub = [r for r in sub_c if st == "all" or r["stance"] == st]
            planned = [r for r in sub if r["predicted_part"]]
            both = [r for r in planned if r["measured_part"]]
            stops = [r for r in planned if r["predicted_end"] == "stops"]
            out[c][st] = {
                "planned_contacts": len(planned),
                "part_match": float(np.mean([r["part_match"] for r in planned])) if planned else float("nan"),
                "missed": float(np.mean([not r["measured_part"] for r in planned])) if planned else float("nan"),
                "mean_time_error_s": _mean([r["time_error_s"] for r in both]),
                "mean_abs_time_error_s": _mean([abs(r["time_error_s"]) for r in both]),
                "impulse_ratio": _mean([r["measured_impulse"] / r["predicted_impulse"] for r in both
                                        if r["part_match"] and r["predicted_impulse"] > 1e-3]),
                "mean_dtheta1_error": _mean([r["measured_dtheta1"] - r["predicted_dtheta1"] for r in both if r["part_match"]]),
                "predicted_stops": len(stops),
                "stopped_as_predicted": float(np.mean([r["stopped_as_predicted"] for r in stops])) if stops else float("nan"),
            }
    return out


def markdown(summary: dict) -> list[str]:
    lines = ["## Transfer: the abstract model's predictions against MJX (`transfer.csv`)", "",
             "| controller | stance | planned contacts | part as planned | missed | time error (ms, mean / abs) "
             "| impulse measured / predicted | settled θ̇1 error (rad/s) | stops as predicted |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c, per in summary.items():
        for st, v in per.items():
            stops = (f"{100 * v['stopped_as_predicted']:.0f}% of {v['predicted_stops']}" if v["predicted_stops"] else "–")
            lines.append(f"| {c} | {st} | {v['planned_contacts']} | {100 * v['part_match']:.0f}% | {100 * v['missed']:.0f}% "
                         f"| {1e3 * v['mean_time_error_s']:+.0f} / {1e3 * v['mean_abs_time_error_s']:.0f} "
                         f"| {v['impulse_ratio']:.2f} | {v['mean_dtheta1_error']:+.2f} | {stops} |")
    return lines + ["", "![transfer](transfer.png)", ""]
