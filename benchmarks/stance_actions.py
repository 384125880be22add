"""Where the MACE policy loses to the DP, per stance: the first contact's action against the DP's.

    python benchmarks/stance_actions.py RUN_DIR [--n 1000] [--seed 2018] [--refine-window W] [--out F.json]

For each stance, ``--n`` held-out states of that stance alone (``eval.py``'s
per-stance sets: the same seed gives the same states), the figures of
``fallmace.evaluation.stance_diagnosis``: both methods' mean reward and max
impulse, the swaps (the DP's first contact then the policy, the policy's first
contact then the DP), how often the actor's raw action was infeasible and the
filter moved it, the mean gap between the two first actions in box fractions,
and the critic's error against the reward the policy's fall reached. ``--refine-window`` evaluates the run's
policy with another query refinement (``ActionFilterConfig.refine_window``; 0: none) than its config's: the same
trained network before and after the refinement.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib

from fallmace import paper
from fallmace.evaluation.stance_diagnosis import stance_report
from fallmace.experiment import load_run

COLUMNS = (("stance", "{}"), ("same_first_share", "{:.1%}"), ("policy_reward", "{:.4f}"), ("dp_reward", "{:.4f}"),
           ("reward_ratio", "{:.1%}"), ("policy_impulse", "{:.3f}"), ("dp_impulse", "{:.3f}"),
           ("dp_then_policy_reward", "{:.4f}"), ("policy_then_dp_reward", "{:.4f}"),
           ("first_contact_ends_both", "{:.1%}"), ("one_contact_policy_reward", "{:.4f}"),
           ("one_contact_dp_reward", "{:.4f}"), ("policy_with_dp_rdot_reward", "{:.4f}"),
           ("dp_with_policy_rdot_reward", "{:.4f}"), ("raw_infeasible_share", "{:.1%}"), ("filter_moved_share", "{:.1%}"),
           ("theta2_gap", "{:.3f}"), ("delta_gap", "{:.3f}"), ("rdot_gap", "{:.3f}"), ("value_error", "{:+.4f}"),
           ("value_abs_error", "{:.4f}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=pathlib.Path)
    ap.add_argument("--n", type=int, default=1000, help="held-out states per stance")
    ap.add_argument("--seed", type=int, default=paper.TEST_SEED, help="seed of the per-stance sets")
    ap.add_argument("--refine-window", type=float, default=None,
                    help="the query refinement's half-width to evaluate with (default: the run's; 0: none)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="write the rows as JSON here")
    args = ap.parse_args()
    run = load_run(args.run_dir)
    exp = run.experiment
    if args.refine_window is not None:
        af = dataclasses.replace(exp.net.action_filter, refine_window=args.refine_window)
        exp = dataclasses.replace(exp, net=dataclasses.replace(exp.net, action_filter=af))
    print(f"{args.run_dir}: refine_window {exp.net.action_filter.refine_window}")
    rows = stance_report(exp, run.params, args.n, args.seed)
    print("| " + " | ".join(c for c, _ in COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for r in rows:
        print("| " + " | ".join(f.format(r[c]) for c, f in COLUMNS) + " |")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
