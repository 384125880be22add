"""``fallmace eval``'s outputs: the evaluation in order, then summary.json, CSVs, plots, report.md and the terminal table."""

from __future__ import annotations

import json
import pathlib

import jax
import numpy as np

from fallmace import paper
from fallmace.evaluation import compare as evaluation
from fallmace.evaluation.cases import dp_tables_seconds, outside_domain, read_states, strategies, sweep, write_cases, write_csv
from fallmace.evaluation.controllers import Controller, JointGuards, Subject, parse_controllers, subject_of_run
from fallmace.experiment import TrainedRun
from fallmace.infra import plots as report
from fallmace.infra.storage import atomic_write_text
from fallmace.model.initial import fixed_states


def run_evaluation(run: TrainedRun, config, out: pathlib.Path, log=print) -> dict:
    """Evaluate ``run`` as ``config`` (an ``EvalConfig``) says and write everything into ``out``; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    unknown = [p for p in config.last_parts if p not in run.experiment.spec.part_names]
    if unknown:  # refused before the evaluation's minutes, not after them
        raise ValueError(f"EvalConfig.last_parts: unknown body part(s) {unknown}; "
                         f"known: {', '.join(run.experiment.spec.part_names)}")
    subject = subject_of_run(run, config.physics) if config.full_body else None
    controllers = mace_run_controllers(config, subject) if config.full_body else None
    state_warnings = []
    if config.states:
        states = read_states(config.states, run.experiment.spec)
        source = f"states from {config.states}"
        model = run.experiment.model
        state_warnings = outside_domain(states, (float(model.table_lo[0]), float(model.table_hi[0])))
        for w in state_warnings:
            log(f"eval.py: warning: --states {config.states}: {w}")
    else:
        states = fixed_states(run.experiment.start, config.seed, config.n_cases)
        source = f"{config.n_cases} states of N0, seed {config.seed}"
    names = run.experiment.spec.part_names
    falls = evaluation.evaluate_both(run.experiment, run.params, states)
    summary = evaluation.summarize(names, falls["policy"], falls["dp"])
    one = jax.tree.map(lambda x: np.asarray(x)[:1], states)
    summary |= evaluation.query_times(run.experiment.net, run.experiment.model, run.params, run.experiment.planner, one,
                                      config.timing_repeats)
    summary["dp_tables_s"] = dp_tables_seconds(run) if config.time_tables else None
    summary |= {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "states": source,
                "state_warnings": state_warnings, "run_dir": str(run.run_dir)}
    write_cases(out / "cases.csv", names, states, falls)
    title = f"{run.experiment.spec.name}: {summary['n_cases']} falls"
    report.reward_histogram(out / "reward_histogram.png", falls["policy"].min_reward, falls["dp"].min_reward, title)
    report.impulse_vs_dtheta1(out / "impulse_vs_dtheta1.png", np.asarray(states.dtheta1), falls["policy"].max_impulse,
                              falls["dp"].max_impulse, title)
    body = None
    if config.full_body:
        from fallmace.evaluation.full_body_report import full_body

        body = full_body(subject, controllers, out / "full_body", config.pushes, config.render, log,
                         random_falls=config.random_falls, random_seed=config.random_seed, random=config.random,
                         settle=config.settle, last_parts=config.last_parts, duration_s=config.fall_duration_s,
                         dynamics=config.random_dynamics)
    strat = strategies(run, body["push_mapping"] if body else None)
    write_csv(out / "strategies.csv", strat)
    if config.stance_cases:
        summary["tail"] = evaluation.stance_tail(run.experiment, run.params, config.stance_cases, config.seed)
        write_csv(out / "tail.csv", summary["tail"])
    sweep_rows = None
    if config.sweep:
        sweep_rows = sweep(run, config.sweep_dtheta1, config.sweep_states, config.seed)
        write_csv(out / "sweep.csv", sweep_rows)
        report.sweep_plot(out / "sweep.png", sweep_rows, f"{run.experiment.spec.name}: stance x initial angular velocity")
    if body:
        a = body["sweep"]["all"]
        summary["full_body"] = {"mean_max_impulse": a["mean_max_impulse"], "tumbles": a["tumbles"],
                                "policy_reduction_vs_unplanned": a.get("policy_reduction_vs_unplanned"),
                                "n_falls": body["n_falls"]}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    text = (markdown(summary, strat, sweep_rows)
            + ("\nFull-body results: [full_body/full_body.md](full_body/full_body.md)\n" if body else ""))
    atomic_write_text(out / "report.md", text)
    log(terminal_table(summary, strat))
    log(f"outputs: {out}")
    return summary


def guards_of(config) -> JointGuards:
    """How ``config`` (an ``EvalConfig``) runs a joint-space policy."""
    return JointGuards(guards=config.joint_guards, onset_deg=config.joint_onset_deg,
                       filter_tau_s=config.joint_filter_tau_s, filter_from=config.joint_filter_from,
                       obs_noise=getattr(config, "obs_noise", 0.0))


def mace_run_controllers(config, subject: Subject) -> list[Controller]:
    """The full-body controllers of a MACE run's evaluation: ``config.controllers`` where given, else Unplanned, DP
    and the policy, with the fine-tuned policy (``--finetuned``; RUN_DIR/finetune where it holds one), the joint
    policy (``--joint-policy``) and the reflex (``--reflex``) where named."""
    from fallmace.experiment import POLICY_FILE

    if config.controllers:
        return parse_controllers(config.controllers, subject, guards_of(config))
    names = ["unplanned", "dp", "policy"]
    default_finetune = subject.mace.run_dir / "finetune" / POLICY_FILE
    if config.finetuned and config.finetuned != "none":
        names.append(f"finetuned:{config.finetuned}")
    elif not config.finetuned and default_finetune.is_file():
        names.append("finetuned")
    if config.joint_policy:
        names.append(f"ppo:{config.joint_policy}")
    if config.reflex:
        names.append(f"reflex:{config.reflex}")
    return parse_controllers(",".join(names), subject, guards_of(config))


def run_body_evaluation(subject: Subject, controllers: list[Controller], config, out: pathlib.Path, run_dir,
                        log=print) -> dict:
    """The full-body evaluation alone, of a run without a MACE run (a PPO policy's, a reflex's): ``out/full_body/``
    and ``out/summary.json``; returns the summary."""
    from fallmace.evaluation.full_body_report import full_body

    body = full_body(subject, controllers, out / "full_body", config.pushes, config.render, log,
                     random_falls=config.random_falls, random_seed=config.random_seed, random=config.random,
                     settle=config.settle, last_parts=config.last_parts, duration_s=config.fall_duration_s,
                     dynamics=config.random_dynamics)
    a = body["sweep"]["all"]
    summary = {"run_dir": str(run_dir), "robot": subject.robot, "controllers": [c.name for c in controllers],
               "sources": {c.name: c.source for c in controllers if c.source},
               "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
               "full_body": {"mean_max_impulse": a["mean_max_impulse"], "mean_head_peak_g": a["mean_head_peak_g"],
                             "tumbles": a["tumbles"], "head_contacts": a["head_contacts"], "n_falls": body["n_falls"]}}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write_text(out / "report.md", f"# Full-body evaluation of `{run_dir}`\n\n"
                      "Results: [full_body/full_body.md](full_body/full_body.md)\n")
    log(f"outputs: {out}")
    return summary


def _fmt(v) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def markdown(summary: dict, strat: list[dict], sweep_rows: list[dict] | None) -> str:
    s, P = summary, paper.ABSTRACT_RESULTS
    lines = [f"# Policy against DP ({s['n_cases']} falls, {s['device']})", "",
             f"States: {s['states']}. Run: `{s['run_dir']}`.", "",
             *(f"**Warning:** {w}." for w in s.get("state_warnings", [])), *([""] if s.get("state_warnings") else []),
             "| | MACE policy | DP | paper (policy / DP) |", "|---|---|---|---|",
             f"| mean reward | {s['policy_mean_reward']:.4f} | {s['dp_mean_reward']:.4f} | "
             f"{P['policy_mean_reward']} / {P['dp_mean_reward']} |",
             f"| mean max impulse (N s) | {s['policy_mean_max_impulse']:.4f} | {s['dp_mean_max_impulse']:.4f} | "
             f"{P['policy_mean_max_impulse']} / {P['dp_mean_max_impulse']} |",
             f"| policy wins (strictly higher reward) | {100 * s['policy_win_rate']:.1f}% | | "
             f"{100 * P['policy_win_rate']:.1f}% |",
             f"| wins with another contact sequence | {s['different_sequence_wins']} | | |",
             f"| falls ending on the torso | {100 * s['policy_torso_rate']:.1f}% | {100 * s['dp_torso_rate']:.1f}% | |",
             f"| ... of which the other method avoids | {s['policy_torso_where_dp_avoids_it']} | "
             f"{s['dp_torso_where_policy_avoids_it']} | |",
             f"| falls ending on the torso, the policy with the DP as its fallback | {100 * s['fallback_torso_rate']:.1f}% "
             f"(the DP plans {100 * s['fallback_dp_share']:.1f}% of the falls; max impulse "
             f"{s['fallback_mean_max_impulse']:.4f} N s) | | |",
             f"| single-state query (ms) | {1e3 * s['policy_query_s']:.3f} | {1e3 * s['dp_query_s']:.3f} | "
             "0.8 / 1000-10000 (2015 DP) |",
             f"| speedup of the policy | {s['speedup']:.0f}x | | 50-400x |"]
    if s.get("dp_tables_s") is not None:
        lines.append(f"| DP tables build (s) | | {s['dp_tables_s']:.1f} | |")
    lines += ["", "![reward histogram](reward_histogram.png)", "",
              "![max impulse against initial angular velocity](impulse_vs_dtheta1.png)", "",
              f"## The 2017 cases (initial states: {strat[0]['initial_state']})", "",
              "| stance | push (N) | θ̇1 (rad/s) | method | contacts (impulse N s) | max impulse |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['stance']} | {r['push_N']:.0f} | {r['dtheta1']:.3f} | {r['method']} | {r['contacts']} | "
              f"{r['max_impulse']:.3f} |" for r in strat]
    if s.get("tail"):
        lines += ["", f"## The tail by stance ({s['tail'][0]['n_cases']} held-out states of each stance)", "",
                  "| stance | ends on the torso: policy | DP | policy with the DP fallback | policy's that DP avoids "
                  "| mean reward: policy | DP |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['stance']} | {100 * r['policy_torso_rate']:.1f}% | {100 * r['dp_torso_rate']:.1f}% | "
                  f"{100 * r['fallback_torso_rate']:.1f}% | "
                  f"{r['policy_torso_where_dp_avoids_it']} | {r['policy_mean_reward']:.4f} | {r['dp_mean_reward']:.4f} |"
                  for r in s["tail"]]
    if sweep_rows:
        lines += ["", "## Sweep: stance x initial angular velocity", "", "![sweep](sweep.png)", "",
                  "| stance | θ̇1 | push est. (N) | policy max j | DP max j | policy sequence | DP sequence |",
                  "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['stance']} | {r['dtheta1']:.2f} | {r['push_N_estimate']:.1f} | {r['policy_mean_max_impulse']:.3f} | "
                  f"{r['dp_mean_max_impulse']:.3f} | {r['policy_top_sequence']} ({100 * r['policy_top_share']:.0f}%) | "
                  f"{r['dp_top_sequence']} ({100 * r['dp_top_share']:.0f}%) |" for r in sweep_rows]
    return "\n".join(lines) + "\n"


def terminal_table(summary: dict, strat: list[dict]) -> str:
    s = summary
    rows = [("", "policy", "DP"), ("mean reward", s["policy_mean_reward"], s["dp_mean_reward"]),
            ("mean max impulse (N s)", s["policy_mean_max_impulse"], s["dp_mean_max_impulse"]),
            ("ends on the torso (%)", 100 * s["policy_torso_rate"], 100 * s["dp_torso_rate"]),
            ("... policy + DP fallback", 100 * s["fallback_torso_rate"], ""),
            ("query (ms)", 1e3 * s["policy_query_s"], 1e3 * s["dp_query_s"])]
    lines = [f"{a:26}{_fmt(b):>12}{_fmt(c):>12}" for a, b, c in rows]
    lines.append(f"policy wins {100 * s['policy_win_rate']:.1f}% of {s['n_cases']} ({s['different_sequence_wins']} with another "
                 f"sequence); policy query {s['speedup']:.0f}x faster on {s['device']}")
    lines += [f"  {r['stance']:10} ends on the torso: policy {100 * r['policy_torso_rate']:.1f}%, DP "
              f"{100 * r['dp_torso_rate']:.1f}%, policy + DP fallback {100 * r['fallback_torso_rate']:.1f}% of {r['n_cases']}"
              for r in s.get("tail", [])]
    lines.append("the 2017 cases:")
    lines += [f"  {r['stance']:10} {r['push_N']:3.0f} N  {r['method']:6} {r['contacts']}" for r in strat]
    return "\n".join(lines)
