"""``eval.py --full-body``: the sweep and the 2017 cases in MJX, written as CSV, Markdown, plots and filmstrips."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from fallmace import paper
from fallmace.body import pictures
from fallmace.evaluation import full_body as evaluate
from fallmace.evaluation import transfer
from fallmace.evaluation.cases import write_csv
from fallmace.infra import plots

TRACES = "traces_2017.npz"
"""The 2017 cases' traces (per controller: qpos (3, T, nq), time (3, T)), for filmstrips and replays."""


def write_traces(path: pathlib.Path, labels: list[str], traces: dict, robot: str) -> None:
    arrays = {f"{c}_{k}": np.asarray(t[k], np.float32) for c, t in traces.items() for k in ("qpos", "time")}
    np.savez_compressed(path, cases=np.asarray(labels), controllers=np.asarray(list(traces)), robot=np.asarray(robot), **arrays)


def render_filmstrips(out: pathlib.Path, mj_model, forward=(0.0, -1.0, 0.0)) -> list[str]:
    """Filmstrip PNGs of the 2017 cases from ``out/traces_2017.npz`` (needs GL); returns their file names."""
    names = []
    with np.load(out / TRACES) as z:
        for c in z["controllers"]:
            for i, label in enumerate(z["cases"]):
                name = f"filmstrip_{str(label).replace(' ', '_')}_{c}.png"
                pictures.filmstrip(out / name, mj_model, z[f"{c}_qpos"][i], z[f"{c}_time"][i], forward)
                names.append(name)
    return names


def full_body(run, out: pathlib.Path, pushes: tuple[float, ...], render: bool = True, log=print) -> dict:
    """Run the full-body evaluation of ``run`` into ``out``; returns its summary (also ``full_body.json``)."""
    out.mkdir(parents=True, exist_ok=True)
    spec = run.experiment.spec
    body = run.experiment.body
    # The sweep: every stance x push, one batch per controller.
    stance = np.repeat(np.arange(len(spec.stances)), len(pushes))
    push = np.tile(np.asarray(pushes, np.float32), len(spec.stances))
    results, _, s0 = evaluate.run_scenarios(run, stance, push)
    rows = evaluate.scenario_rows(spec, stance, push, results, s0)
    write_csv(out / "full_body_sweep.csv", rows)
    summary = {"sweep": evaluate.sweep_summary(rows), "pushes_N": list(pushes), "n_falls": len(rows)}
    stance_names = [st.name for st in spec.stances]
    moves = transfer.transfer_rows(spec.part_names, stance_names, stance, push, results)
    if moves:
        write_csv(out / "transfer.csv", moves)
    plots.transfer_plot(out / "transfer.png", moves)
    summary["transfer"] = transfer.transfer_summary(moves)
    # The 2017 cases with traces: Table I, impulse profiles, filmstrips.
    cs = np.asarray([spec.stance_index(s) for s, _ in paper.CASES])
    cp = np.asarray([f for _, f in paper.CASES], np.float32)
    res, traces, s0c = evaluate.run_scenarios(run, cs, cp, trace=True)
    table = evaluate.scenario_rows(spec, cs, cp, res, s0c)
    for r in table:
        published = paper.TABLE_I.get((r["stance"], r["push_N"]))
        r["paper_max_impulse"] = published[evaluate.CONTROLLERS.index(r["controller"])] if published else None
    write_csv(out / "table1.csv", table)
    summary["table1"] = table
    summary["push_mapping"] = [{"stance": s, "push_N": f, "theta1": float(s0c.theta1[i]), "dtheta1": float(s0c.dtheta1[i]),
                                "r1": float(s0c.r1[i]), "dr1": float(s0c.dr1[i])} for i, (s, f) in enumerate(paper.CASES)]
    labels = [f"{s} {f:.0f}N" for s, f in paper.CASES]
    tr = {c: {k: np.asarray(v) for k, v in t.items()} for c, t in traces.items()}
    pictures.impulse_profiles(out / "impulse_profiles.png", labels, tr)
    write_traces(out / TRACES, labels, tr, str(run.experiment.config.robot))
    summary["filmstrips"] = []
    if render:
        ok, why = pictures.gl_available()
        if ok:
            summary["filmstrips"] = render_filmstrips(out, body.scene.mj_model, body.scene.forward)
        else:
            log(f"filmstrips skipped: {why} "
                f"(render them later where GL works: python -m fallmace.evaluation.full_body_report {out})")
            summary["filmstrips_skipped"] = why
    (out / "full_body.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    (out / "full_body.md").write_text(markdown(summary))
    log(terminal(summary))
    return summary


def markdown(summary: dict) -> str:
    lines = ["# Full-body falls (MJX)", "", "## The 2017 cases (Table I)", "",
             "| initial pose | push (N) | controller | contact sequence (impulse N s) | max impulse (N s) | paper "
             "| head peak (G) | torso pitch max (°) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in summary["table1"]:
        paper = "" if r["paper_max_impulse"] is None else f"{r['paper_max_impulse']:.2f}"
        pitch = ""
        if "max_torso_pitch_deg" in r:
            pitch = f"{r['max_torso_pitch_deg']:.0f}" + (" (tumbled)" if r.get("tumbled") else "")
        lines.append(f"| {r['stance']} | {r['push_N']:.0f} | {r['controller']} | {r['contacts']} | "
                     f"{r['max_impulse']:.3f} | {paper} | {r['head_peak_g']:.1f} | {pitch} |")
    lines += ["", "Measured push mapping (abstract state at the push's end):", "",
              "| stance | push (N) | θ1 | θ̇1 (rad/s) | r1 (m) |", "|---|---|---|---|---|"]
    lines += [f"| {p['stance']} | {p['push_N']:.0f} | {p['theta1']:.3f} | {p['dtheta1']:.3f} | {p['r1']:.3f} |"
              for p in summary["push_mapping"]]
    lines += ["", "![impulse profiles](impulse_profiles.png)", "",
              f"## Sweep ({summary['n_falls']} falls, pushes {summary['pushes_N']} N)", "",
              "| stance | Unplanned | DP | policy | policy's reduction against Unplanned | head G (U / DP / policy) "
              "| tumbles (U / DP / policy) |",
              "|---|---|---|---|---|---|---|"]
    for st, v in summary["sweep"].items():
        m, h = v["mean_max_impulse"], v["mean_head_peak_g"]
        t = v.get("tumbles", {})
        lines.append(f"| {st} | {m['unplanned']:.3f} | {m['dp']:.3f} | {m['policy']:.3f} | "
                     f"{100 * v['policy_reduction_vs_unplanned']:+.0f}% "
                     f"| {h['unplanned']:.1f} / {h['dp']:.1f} / {h['policy']:.1f} "
                     f"| {t.get('unplanned', 0)} / {t.get('dp', 0)} / {t.get('policy', 0)} |")
    if "transfer" in summary:
        lines += [""] + transfer.markdown(summary["transfer"])
    lines += [""] + [f"![{f}]({f})" for f in summary.get("filmstrips", [])]
    if summary.get("filmstrips_skipped"):
        lines += ["", f"Filmstrips skipped: {summary['filmstrips_skipped']}."]
    return "\n".join(lines) + "\n"


def terminal(summary: dict) -> str:
    lines = ["full body (MJX), the 2017 cases:"]
    lines += [f"  {r['stance']:10} {r['push_N']:3.0f} N {r['controller']:9} {r['max_impulse']:6.3f} N s  "
              f"{r['head_peak_g']:5.1f} G  {r['contacts']}" for r in summary["table1"]]
    a = summary["sweep"]["all"]
    m = a["mean_max_impulse"]
    lines.append(f"  sweep mean max impulse: Unplanned {m['unplanned']:.3f}, DP {m['dp']:.3f}, policy {m['policy']:.3f} "
                 f"({100 * a['policy_reduction_vs_unplanned']:+.0f}% against Unplanned)")
    t = a.get("tumbles", {})
    lines.append(f"  falls over the head (torso pitch past {180:.0f} deg): Unplanned {t.get('unplanned', 0)}, "
                 f"DP {t.get('dp', 0)}, policy {t.get('policy', 0)} of {summary['n_falls'] // 3} each")
    return "\n".join(lines)


def main(argv=None) -> None:
    """``python -m fallmace.evaluation.full_body_report FULL_BODY_DIR``: render the filmstrips of an earlier
    ``eval.py --full-body`` (its traces file, which names the robot) on a machine with GL (MUJOCO_GL=egl or osmesa)."""
    import sys

    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        raise SystemExit(main.__doc__)
    out = pathlib.Path(args[0])
    if not (out / TRACES).is_file():
        raise SystemExit(f"no {TRACES} in {out}: run eval.py RUN_DIR --full-body first")
    ok, why = pictures.gl_available()
    if not ok:
        raise SystemExit(f"cannot render: {why}")
    with np.load(out / TRACES) as z:
        robot = str(z["robot"])
    scene = make_scene(load_robot(robot))
    names = render_filmstrips(out, scene.mj_model, scene.forward)
    summary_path = out / "full_body.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        summary["filmstrips"], _ = names, summary.pop("filmstrips_skipped", None)
        summary_path.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        (out / "full_body.md").write_text(markdown(summary))
    print("\n".join(str(out / n) for n in names))


if __name__ == "__main__":
    main()
