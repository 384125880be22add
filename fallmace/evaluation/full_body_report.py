"""``fallmace eval --full-body``: the sweep and the 2017 cases in MJX, written as CSV, Markdown, plots and filmstrips."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import numpy as np

from fallmace import paper
from fallmace.body import falls, pictures
from fallmace.config import DynamicsConfig, RandomFallsConfig
from fallmace.evaluation import full_body as evaluate
from fallmace.evaluation import transfer
from fallmace.evaluation.cases import write_csv
from fallmace.infra import plots
from fallmace.infra.runtime import release_compiled_code
from fallmace.infra.storage import atomic_write_text
from fallmace.model.initial import robot_cases, sweep_pushes
from fallmace.sim.robot import push_direction

TRACES = "traces_2017.npz"
"""The 2017 cases' traces (per controller: qpos (3, T, nq), time (3, T)), for filmstrips and replays."""
TRACES_DIRECTIONS = "traces_directions.npz"
"""Traces of the randomised set's hardest fall of each of the eight push directions (``direction_falls``; written
where pushes have directions), in ``TRACES``'s format with each fall's push angle (``angles``, rad)."""


def write_traces(path: pathlib.Path, labels: list[str], traces: dict, robot: str, angles=None) -> None:
    arrays = {f"{c}_{k}": np.asarray(t[k], np.float32) for c, t in traces.items() for k in ("qpos", "time")}
    if angles is not None:
        arrays["angles"] = np.asarray(angles, np.float32)
    np.savez_compressed(path, cases=np.asarray(labels), controllers=np.asarray(list(traces)), robot=np.asarray(robot), **arrays)


def fall_direction(scene, angle: float) -> np.ndarray:
    """The world direction (3,) of a push ``angle`` rad from the robot's forward axis, turning left."""
    return push_direction(scene.forward, scene.up, angle)


def traced_files(out: pathlib.Path, scene):
    """Each traces file in ``out`` (the 2017 cases, then the falls of every push direction): (its arrays, its
    controllers, its cases as (label, the direction each is seen side-on to), whether it is the directions')."""
    for traces in (TRACES, TRACES_DIRECTIONS):
        if not (out / traces).is_file():
            continue
        with np.load(out / traces) as z:
            angles = z["angles"] if "angles" in z.files else None
            cases = [(str(label), scene.forward if angles is None else fall_direction(scene, float(angles[i])))
                     for i, label in enumerate(z["cases"])]
            yield z, [str(c) for c in z["controllers"]], cases, angles is not None


def render_filmstrips(out: pathlib.Path, scene) -> list[str]:
    """Filmstrip PNGs (needs GL) of the 2017 cases (``out/traces_2017.npz``, seen from the side of the forward axis)
    and of the traced falls of every push direction (``out/traces_directions.npz``, each seen side-on to its push,
    to 1.5 s) of ``scene``'s robot, framed by its camera settings (``RobotSpec.camera_distance``, ``camera_height``);
    returns their file names."""
    spec = scene.spec
    names = []
    for z, controllers, cases, directional in traced_files(out, scene):
        for c in controllers:
            for i, (label, forward) in enumerate(cases):
                name = f"filmstrip_{label.replace(' ', '_')}_{c}.png"
                pictures.filmstrip(out / name, scene.mj_model, z[f"{c}_qpos"][i], z[f"{c}_time"][i], forward,
                                   until_s=1.5 if directional else 1.0, distance=spec.camera_distance,
                                   height=spec.camera_height)
                names.append(name)
    return names


def render_videos(out: pathlib.Path, scene, size=(320, 280)) -> list[str]:
    """One video per traced fall (the 2017 cases and the falls of every push direction), its controllers side by
    side in the traces' order (Unplanned first), the camera side-on to the push as the filmstrips'; MP4 with the
    ``video`` extra, else GIF; returns their file names."""
    from fallmace.sim.video import write_video

    spec = scene.spec
    names = []
    for z, controllers, cases, _ in traced_files(out, scene):
        for i, (label, forward) in enumerate(cases):
            path = write_video(out / f"video_{label.replace(' ', '_')}", scene.mj_model,
                               [z[f"{c}_qpos"][i] for c in controllers], [z[f"{c}_time"][i] for c in controllers],
                               forward, size=size, distance=spec.camera_distance, height=spec.camera_height)
            names.append(path.name)
    return names


DIRECTIONS = ((0.0, "forward"), (45.0, "forward_left"), (90.0, "left"), (135.0, "back_left"), (180.0, "back"),
              (225.0, "back_right"), (270.0, "right"), (315.0, "forward_right"))
"""The eight push directions (degrees from forward, turning left: 90 pushes the robot to its left, from its right)
and the labels of the falls they start."""


def direction_falls(push_angle: np.ndarray, push: np.ndarray, half_width_deg: float = 22.5) -> list[tuple[int, str]]:
    """(index, label) of the strongest push within ``half_width_deg`` of each of ``DIRECTIONS`` (none for a
    direction without one); ``push_angle`` (B,) rad, ``push`` (B,) N. Label: 'left 6N'."""
    angle = np.degrees(np.asarray(push_angle)) % 360.0
    picks = []
    for centre, name in DIRECTIONS:
        inside = np.flatnonzero(np.abs((angle - centre + 180.0) % 360.0 - 180.0) <= half_width_deg)
        if inside.size:
            i = int(inside[np.argmax(np.asarray(push)[inside])])
            picks.append((i, f"{name} {float(push[i]):.0f}N"))
    return picks


def trace_directions(subject, controllers, out: pathlib.Path, start: falls.Starts, hold_s: float, **ctrl) -> list[dict]:
    """Rerun ``direction_falls`` of the randomised ``start`` with traces into ``out/TRACES_DIRECTIONS`` (``ctrl``: as
    ``evaluate.run_scenarios``); returns one row per fall and controller (``evaluate.scenario_rows``, with its index
    in the set and its label)."""
    picks = direction_falls(start.push_angle, start.push)
    if not picks:
        return []
    idx = np.asarray([i for i, _ in picks])
    sub = jax.tree.map(lambda x: np.asarray(x)[idx], start)
    results, traces, s0 = evaluate.run_scenarios(subject, controllers, sub.stance, sub.push, start=sub, hold_s=hold_s,
                                                 trace=True, **ctrl)
    labels = [label for _, label in picks]
    write_traces(out / TRACES_DIRECTIONS, labels,
                 {c: {k: np.asarray(v) for k, v in t.items()} for c, t in traces.items()}, subject.robot,
                 angles=sub.push_angle)
    rows = evaluate.scenario_rows(subject.spec, sub.stance, sub.push, results, s0)
    for r, j in zip(rows, np.repeat(np.arange(len(picks)), len(results))):
        r["index"], r["label"] = int(idx[j]), labels[j]
        r["push_angle_deg"] = float(np.degrees(sub.push_angle[j]))
    return rows


def full_body(subject, controllers, out: pathlib.Path, pushes: tuple[float, ...] = (), render: bool = True, log=print,
              random_falls: int = 0, random_seed: int = paper.TEST_SEED, random: RandomFallsConfig = RandomFallsConfig(),
              settle: str = "stance", last_parts: tuple[str, ...] = (), duration_s: float = falls.DURATION_S,
              dynamics: DynamicsConfig = DynamicsConfig()) -> dict:
    """Run the full-body evaluation of ``controllers`` (``evaluation.controllers``) on ``subject``'s robot into
    ``out``; returns its summary (also ``full_body.json``).

    ``random_falls``: also that many randomised falls (``falls.random_starts`` with ``random``, drawn with
    ``random_seed``), each on a robot perturbed by ``dynamics`` (``body.dynamics``; every controller on the same
    perturbed robots). ``settle``: the planning controllers' idle pose (``controllers.SETTLE``); ``last_parts``: the
    parts after whose landing they plan nothing more. ``duration_s``: every fall's length from the push's start (s)."""
    out.mkdir(parents=True, exist_ok=True)
    spec = subject.spec
    stance_names = [st.name for st in spec.stances]
    pushes, cases = sweep_pushes(spec, pushes), robot_cases(spec)
    ctrl = {"settle": settle, "last_parts": tuple(spec.part_index(p) for p in last_parts), "duration_s": duration_s}
    joint = next((c.inputs for c in controllers if c.name == evaluate.JOINT), None)
    # The sweep: every stance x push, one batch per controller.
    stance = np.repeat(np.arange(len(spec.stances)), len(pushes))
    push = np.tile(np.asarray(pushes, np.float32), len(spec.stances))
    results, _, s0 = evaluate.run_scenarios(subject, controllers, stance, push, **ctrl)
    rows = evaluate.scenario_rows(spec, stance, push, results, s0)
    write_csv(out / "full_body_sweep.csv", rows)
    summary = {"sweep": evaluate.sweep_summary(rows), "pushes_N": list(pushes), "n_falls": len(stance),
               "controllers": list(results), "settle": settle, "last_parts": list(last_parts), "duration_s": duration_s,
               "physics": dataclasses.asdict(subject.scene.physics)}
    if joint is not None:
        summary["joint_guards"] = guard_settings(joint)
    moves = transfer.transfer_rows(spec.part_names, stance_names, stance, push, results)
    if moves:
        write_csv(out / "transfer.csv", moves)
    plots.transfer_plot(out / "transfer.png", moves)
    summary["transfer"] = transfer.transfer_summary(moves)
    release_compiled_code()  # each stage compiles its own rollouts (other batch sizes): free the last stage's
    if random_falls:
        summary["random"] = random_set(subject, controllers, out, random_falls, random_seed, random, log, **ctrl,
                                       dynamics=dynamics)
        release_compiled_code()
    # The 2017 cases with traces: Table I, impulse profiles, filmstrips.
    cs = np.asarray([spec.stance_index(s) for s, _ in cases])
    cp = np.asarray([f for _, f in cases], np.float32)
    res, traces, s0c = evaluate.run_scenarios(subject, controllers, cs, cp, trace=True, **ctrl)
    table = evaluate.scenario_rows(spec, cs, cp, res, s0c)
    for r in table:
        published = paper.TABLE_I.get((r["stance"], r["push_N"]))
        column = evaluate.CONTROLLERS.index(r["controller"]) if r["controller"] in evaluate.CONTROLLERS else None
        r["paper_max_impulse"] = published[column] if published and column is not None else None
    write_csv(out / "table1.csv", table)
    summary["table1"] = table
    summary["push_mapping"] = [{"stance": s, "push_N": f, "theta1": float(s0c.theta1[i]), "dtheta1": float(s0c.dtheta1[i]),
                                "r1": float(s0c.r1[i]), "dr1": float(s0c.dr1[i])} for i, (s, f) in enumerate(cases)]
    labels = [f"{s} {f:.0f}N" for s, f in cases]
    tr = {c: {k: np.asarray(v) for k, v in t.items()} for c, t in traces.items()}
    pictures.impulse_profiles(out / "impulse_profiles.png", labels, tr)
    write_traces(out / TRACES, labels, tr, subject.robot)
    summary["targets"] = targets(summary)
    summary["filmstrips"] = []
    if render:
        ok, why = pictures.gl_available()
        if ok:
            summary["filmstrips"] = render_filmstrips(out, subject.scene)
        else:
            log(f"filmstrips skipped: {why} "
                f"(render them later where GL works: fallmace filmstrips {out})")
            summary["filmstrips_skipped"] = why
    atomic_write_text(out / "full_body.json", json.dumps(summary, indent=2, default=float) + "\n")
    atomic_write_text(out / "full_body.md", markdown(summary))
    log(terminal(summary))
    return summary


RANDOM_STARTS = "random_falls.npz"
"""The randomised set's starts (``falls.Starts`` fields) and seed, to replay it."""


def random_set(subject, controllers, out: pathlib.Path, n: int, seed: int, cfg: RandomFallsConfig, log=print,
               settle: str = "stance", last_parts: tuple[int, ...] = (), duration_s: float = falls.DURATION_S,
               dynamics: DynamicsConfig = DynamicsConfig()) -> dict:
    """``n`` randomised falls in one batch per controller (on robots perturbed by ``dynamics``, the same for every
    controller): ``random_falls.csv``, ``random_falls.npz`` and their summary (as the sweep's, with the wall time)."""
    spec, scene = subject.spec, subject.scene
    ctrl = {"settle": settle, "last_parts": last_parts, "duration_s": duration_s}
    start = jax.tree.map(np.asarray, falls.random_starts(scene, jax.random.PRNGKey(seed), n, cfg, None, dynamics))
    fields = {f.name: getattr(start, f.name) for f in dataclasses.fields(start) if f.name != "dyn"}
    if start.dyn is not None:  # each fall's perturbed model fields and delay, to replay it
        fields |= {f"dyn_{f.name}": getattr(start.dyn, f.name) for f in dataclasses.fields(start.dyn)}
    np.savez_compressed(out / RANDOM_STARTS, seed=np.asarray(seed), **fields)
    t0 = time.perf_counter()
    results, _, s0 = evaluate.run_scenarios(subject, controllers, start.stance, start.push, start=start,
                                            hold_s=cfg.push_s_max, **ctrl)
    wall = time.perf_counter() - t0
    rows = evaluate.scenario_rows(spec, start.stance, start.push, results, s0)
    for r, i in zip(rows, np.repeat(np.arange(n), len(results))):
        r["push_s"], r["push_offset_m"] = float(start.push_s[i]), float(np.linalg.norm(start.push_offset[i]))
        r["push_angle_deg"] = float(np.degrees(start.push_angle[i]))
    write_csv(out / "random_falls.csv", rows)
    log(f"randomised set: {n} falls x {len(results)} controllers in {wall:.0f} s")
    summary = {"n": n, "seed": seed, "config": dataclasses.asdict(cfg), "dynamics": dataclasses.asdict(dynamics),
               "wall_s": wall,
               "summary": evaluate.sweep_summary(rows)}
    if cfg.push_angle_max > 0:
        summary["directions"] = evaluate.direction_summary(rows)
        from fallmace.rl.env import feet_parts

        feet = [spec.part_names[i] for i in feet_parts(subject.scene)]
        summary["contact_sectors"] = evaluate.contact_sectors(rows, feet)
        plots.direction_plot(out / "directions.png", summary["directions"], {c: NAMES.get(c, c) for c in results})
        release_compiled_code()
        summary["traced_directions"] = trace_directions(subject, controllers, out, start, cfg.push_s_max, **ctrl)
    return summary


def targets(summary: dict) -> list[dict]:
    """The issue's targets, each measured: (target, controller, value, met)."""
    out = []
    planned = [c for c in summary["controllers"] if c not in ("unplanned", "dp")]
    sets = [("sweep", summary["sweep"]["all"])]
    if "random" in summary:
        sets.append(("random", summary["random"]["summary"]["all"]))
    for c in planned:
        for name, a in sets:
            m, h = a["mean_max_impulse"], a["mean_head_peak_g"]
            change = 100 * (m[c] / m["unplanned"] - 1)
            if "dp" in m:
                out.append({"target": f"{name}: mean max impulse at least 50% below Unplanned and below DP",
                            "controller": c, "value": f"{m[c]:.3f} against {m['unplanned']:.3f} / {m['dp']:.3f} "
                            f"({change:+.0f}%)", "met": bool(m[c] <= 0.5 * m["unplanned"] and m[c] < m["dp"])})
            else:
                out.append({"target": f"{name}: mean max impulse at least 50% below Unplanned", "controller": c,
                            "value": f"{m[c]:.3f} against {m['unplanned']:.3f} ({change:+.0f}%)",
                            "met": bool(m[c] <= 0.5 * m["unplanned"])})
            out.append({"target": f"{name}: mean head peak at least 40% below Unplanned", "controller": c,
                        "value": f"{h[c]:.1f} G against {h['unplanned']:.1f} G ({100 * (h[c] / h['unplanned'] - 1):+.0f}%)",
                        "met": bool(h[c] <= 0.6 * h["unplanned"])})
            t = a["tumbles"]
            out.append({"target": f"{name}: no tumbles where Unplanned does not tumble", "controller": c,
                        "value": f"{t[c]} of {a['n_falls']} (Unplanned {t['unplanned']})", "met": t[c] <= t["unplanned"]})
        cases = {(r["stance"], r["push_N"]): {} for r in summary["table1"]}
        for r in summary["table1"]:
            cases[(r["stance"], r["push_N"])][r["controller"]] = r["max_impulse"]
        for (st, f), v in cases.items():
            if "dp" not in v:
                out.append({"target": f"{st} {f:.0f} N: controller below Unplanned", "controller": c,
                            "value": f"{v[c]:.3f} / {v['unplanned']:.3f}", "met": bool(v[c] < v["unplanned"])})
                continue
            out.append({"target": f"{st} {f:.0f} N: controller below DP below Unplanned", "controller": c,
                        "value": f"{v[c]:.3f} / {v['dp']:.3f} / {v['unplanned']:.3f}",
                        "met": bool(v[c] < v["dp"] < v["unplanned"])})
    return out


NAMES = {"unplanned": "Unplanned", "dp": "DP", "policy": "policy (abstract)", evaluate.FINETUNED: "policy (fine-tuned)",
         evaluate.JOINT: "PPO (joint space)", evaluate.REFLEX: "reflex (joint space, CEM)"}


def _set_table(per_stance: dict, controllers: list[str]) -> list[str]:
    lines = ["| stance | falls | mean max impulse (N s) (its change against Unplanned) | mean head peak (G) | tumbles | "
             "head or chest on the floor |", "|---|---|---|---|---|---|"]
    for st, v in per_stance.items():
        m, h, t = v["mean_max_impulse"], v["mean_head_peak_g"], v.get("tumbles", {})
        red = " / ".join(f"{100 * (m[c] / m['unplanned'] - 1):+.0f}%" for c in controllers if c != "unplanned")
        impulses = " / ".join(f"{m[c]:.3f}" for c in controllers)
        heads = " / ".join(f"{h[c]:.1f}" for c in controllers)
        tumbles = " / ".join(str(t.get(c, 0)) for c in controllers)
        touched = " / ".join(str(v.get("head_contacts", {}).get(c, 0)) for c in controllers)
        lines.append(f"| {st} | {v.get('n_falls', '')} | {impulses} ({red}) | {heads} | {tumbles} | {touched} |")
    return lines


def direction_table(directions: list[dict], controllers: list[str]) -> list[str]:
    """Markdown rows of ``evaluate.direction_summary``: per push-direction sector, each controller's mean max impulse
    with its change against Unplanned, and its tumbles. The DP and the MACE policies plan in the sagittal plane only:
    off it their figures measure a controller used outside its model."""
    sagittal = [c for c in controllers if c in ("dp", "policy", evaluate.FINETUNED)]
    note = (f"{', '.join(NAMES.get(c, c) for c in sagittal)}: sagittal models, used here outside their plane "
            "(a push within 22.5° of forward is the only sector they model)." if sagittal else "")
    head = " | ".join(NAMES.get(c, c) for c in controllers)
    lines = ["Push direction: 0° a push from behind (a forward fall), 90° from the robot's right (a fall to its left), "
             "180° from the front. Mean max impulse (N s), its change against Unplanned, [tumbles]. " + note, "",
             f"| direction (°) | falls | {head} |", "|---|---|" + "---|" * len(controllers)]
    for d in directions:
        m, t = d["mean_max_impulse"], d["tumbles"]
        cells = [f"{m[c]:.3f}" + ("" if c == "unplanned" else f" ({100 * (m[c] / m['unplanned'] - 1):+.0f}%)")
                 + f" [{t[c]}]" for c in controllers]
        lines.append(f"| {d['direction_deg']:.0f} | {d['n_falls']} | " + " | ".join(cells) + " |")
    return lines


def contact_sector_table(entries: list[dict], controllers: list[str]) -> list[str]:
    """Markdown rows of ``evaluate.contact_sectors``: per push-direction sector and controller, the parts that land
    first and second beyond the feet (the two most common, with their shares) and the falls whose head part touched."""
    pct = lambda pairs: ", ".join(f"{n} {100 * s:.0f}%" for n, s in pairs)  # noqa: E731
    lines = ["The parts that land first and second beyond the feet (the two most common, with their shares of the "
             "sector's falls; none: no further landing), and the falls whose head or chest touched the floor.", "",
             "| direction (°) | controller | first | second | head or chest on the floor |", "|---|---|---|---|---|"]
    for e in entries:
        for c in controllers:
            lines.append(f"| {e['direction_deg']:.0f} | {NAMES.get(c, c)} | {pct(e['first'][c])} | "
                         f"{pct(e['second'][c])} | {e['head_contacts'][c]}/{e['n_falls']} |")
    return lines


def guard_settings(joint) -> dict:
    """The joint-space policy's guards (``rl.controller.JointPolicyInputs``) as plain numbers: onset (deg), target
    filter (s) and when it starts, hold (s; None: never)."""
    hold = float(joint.hold_after_s)
    return {"onset_deg": float(np.degrees(float(joint.onset_tilt))), "filter_tau_s": float(joint.filter_tau),
            "filter_from": "onset" if bool(joint.filter_from_onset) else "landing",
            "hold_after_s": hold if np.isfinite(hold) else None} | (
                {"obs_noise": float(joint.obs_noise)} if getattr(joint, "obs_noise", 0.0) > 0 else {})


def guard_text(g: dict | None) -> str:
    """One sentence on how the joint-space policy ran ('' where none ran)."""
    if g is None:
        return ""
    tau = g.get("filter_tau_s", g.get("landing_tau_s", 0.0))  # files written before the filter could start at onset
    onset = g.get("filter_from", "landing") == "onset"
    noise = (f" It sensed through noise of {g['obs_noise']:g} (standard deviation, in the observation's units)."
             if g.get("obs_noise") else "")
    if g["onset_deg"] == 0 and g["hold_after_s"] is None and (tau == 0 or onset):
        bare = "PPO (joint space) ran as trained, without its guards (--no-joint-guards)"
        if tau == 0:
            return bare + "." + noise
        return f"{bare}, with the target filter it was trained under ({tau:g} s) from its first query.{noise}"
    when = "from its first query" if onset else "once landed"
    hold = "never" if g["hold_after_s"] is None else f"from {g['hold_after_s']:g} s"
    return (f"PPO (joint space) ran with its guards (docs/rl.md): it acts once the torso has tilted {g['onset_deg']:g}° "
            f"from its stance, its targets are low-passed ({tau:g} s) {when}, and held {hold}.{noise}")


def markdown(summary: dict) -> str:
    controllers = summary.get("controllers", list(evaluate.CONTROLLERS))
    length = summary.get("duration_s", falls.DURATION_S)
    guards = guard_text(summary.get("joint_guards"))
    lines = ["# Full-body falls (MJX)", "", f"Each fall runs {length:g} s from the push's start."
             + (f" {guards}" if guards else ""), "",
             "## The 2017 cases (Table I)", "",
             "| initial pose | push (N) | controller | contact sequence (impulse N s) | max impulse (N s) | paper "
             "| head peak (G) | torso pitch max (°) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in summary["table1"]:
        paper_j = "" if r["paper_max_impulse"] is None else f"{r['paper_max_impulse']:.2f}"
        pitch = ""
        if "max_torso_pitch_deg" in r:
            pitch = f"{r['max_torso_pitch_deg']:.0f}" + (" (tumbled)" if r.get("tumbled") else "")
        lines.append(f"| {r['stance']} | {r['push_N']:.0f} | {r['controller']} | {r['contacts']} | "
                     f"{r['max_impulse']:.3f} | {paper_j} | {r['head_peak_g']:.1f} | {pitch} |")
    lines += ["", "Measured push mapping (abstract state at the push's end):", "",
              "| stance | push (N) | θ1 | θ̇1 (rad/s) | r1 (m) |", "|---|---|---|---|---|"]
    lines += [f"| {p['stance']} | {p['push_N']:.0f} | {p['theta1']:.3f} | {p['dtheta1']:.3f} | {p['r1']:.3f} |"
              for p in summary["push_mapping"]]
    order = " / ".join(NAMES.get(c, c) for c in controllers)
    lines += ["", "![impulse profiles](impulse_profiles.png)", "",
              f"## Sweep ({summary['n_falls']} falls per controller, pushes {summary['pushes_N']} N)", "",
              f"Means per stance, controllers in the order {order}; the percentages are the changes against "
              "Unplanned (negative: lower); a tumble is a fall whose torso turned past 180° about any horizontal axis (over "
              "the head, backward over the back or rolled over sideways; ``rollout.tumbled``); the last "
              "column counts the falls whose head part (robot.toml's 'head': the head and chest on the BioloidGP) "
              "touched the floor.", ""]
    lines += _set_table(summary["sweep"], controllers)
    if "random" in summary:
        r = summary["random"]
        lines += ["", f"## Randomised set ({r['n']} falls, seed {r['seed']}, {r['wall_s']:.0f} s for all controllers)", "",
                  f"Jitter: {r['config']} (`random_falls.csv`, `random_falls.npz`)."
                  + (f" Perturbed dynamics per fall: {r['dynamics']}."
                     if r.get("dynamics") and DynamicsConfig(**r["dynamics"]).active else ""), ""]
        lines += _set_table(r["summary"], controllers)
        if r.get("directions"):
            lines += ["", "### By push direction", ""] + direction_table(r["directions"], controllers)
            lines += ["", "![max impulse by push direction](directions.png)"]
        if r.get("contact_sectors"):
            lines += ["", "### First and second landings by push direction", ""]
            lines += contact_sector_table(r["contact_sectors"], controllers)
        if r.get("traced_directions"):
            lines += ["", "### The hardest fall of each push direction (traced; filmstrips below)", "",
                      "| fall | set index | push direction (°) | controller | contact sequence (impulse N s) | "
                      "max impulse (N s) | head peak (G) |", "|---|---|---|---|---|---|---|"]
            lines += [f"| {w['label']} | {w['index']} | {w['push_angle_deg']:.0f} | "
                      f"{NAMES.get(w['controller'], w['controller'])} | {w['contacts']} | {w['max_impulse']:.3f} | "
                      f"{w['head_peak_g']:.1f} |" for w in r["traced_directions"]]
    if summary.get("targets"):
        lines += ["", "## Targets", "", "| target | controller | measured | met |", "|---|---|---|---|"]
        lines += [f"| {t['target']} | {t['controller']} | {t['value']} | {'yes' if t['met'] else 'no'} |"
                  for t in summary["targets"]]
    if "transfer" in summary:
        lines += [""] + transfer.markdown(summary["transfer"])
    lines += [""] + [f"![{f}]({f})" for f in summary.get("filmstrips", [])]
    if summary.get("videos"):
        lines += ["", "Videos (controllers side by side, in the table's order): "
                  + ", ".join(f"[{v}]({v})" for v in summary["videos"]) + "."]
    if summary.get("filmstrips_skipped"):
        lines += ["", f"Filmstrips skipped: {summary['filmstrips_skipped']}."]
    return "\n".join(lines) + "\n"


def terminal(summary: dict) -> str:
    controllers = summary.get("controllers", list(evaluate.CONTROLLERS))
    lines = ["full body (MJX), the 2017 cases:"]
    lines += [f"  {r['stance']:10} {r['push_N']:3.0f} N {r['controller']:9} {r['max_impulse']:6.3f} N s  "
              f"{r['head_peak_g']:5.1f} G  {r['contacts']}" for r in summary["table1"]]
    sets = [("sweep", summary["sweep"]["all"])] + ([("randomised set", summary["random"]["summary"]["all"])]
                                                   if "random" in summary else [])
    for name, a in sets:
        m, t = a["mean_max_impulse"], a.get("tumbles", {})
        lines.append(f"  {name} ({a.get('n_falls', '?')} falls) mean max impulse: "
                     + ", ".join(f"{NAMES.get(c, c)} {m[c]:.3f}" for c in controllers)
                     + "; tumbles: " + ", ".join(f"{NAMES.get(c, c)} {t.get(c, 0)}" for c in controllers))
    return "\n".join(lines)


def cli(argv=None) -> None:
    """``fallmace filmstrips FULL_BODY_DIR [--video]``: render the filmstrips of an earlier ``fallmace eval
    --full-body`` (its traces file, which names the robot) on a machine with GL (MUJOCO_GL=egl or osmesa); with
    ``--video``, also a video of each traced fall with its controllers side by side (``render_videos``)."""
    import sys

    from fallmace.body.scene import make_scene
    from fallmace.model.robot import load_robot

    args = list(sys.argv[1:] if argv is None else argv)
    video = "--video" in args
    args = [a for a in args if a != "--video"]
    if len(args) != 1 or args[0] in ("-h", "--help"):
        raise SystemExit(cli.__doc__)
    out = pathlib.Path(args[0])
    traces = [out / n for n in (TRACES, TRACES_DIRECTIONS) if (out / n).is_file()]
    if not traces:
        raise SystemExit(f"no {TRACES} or {TRACES_DIRECTIONS} in {out}: run fallmace eval RUN_DIR --full-body first")
    ok, why = pictures.gl_available()
    if not ok:
        raise SystemExit(f"cannot render: {why}")
    with np.load(traces[0]) as z:
        robot = str(z["robot"])
    scene = make_scene(load_robot(robot))
    names = render_filmstrips(out, scene)
    videos = render_videos(out, scene) if video else []
    summary_path = out / "full_body.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        summary["filmstrips"], _ = names, summary.pop("filmstrips_skipped", None)
        if videos:
            summary["videos"] = videos
        atomic_write_text(summary_path, json.dumps(summary, indent=2, default=float) + "\n")
        atomic_write_text(out / "full_body.md", markdown(summary))
    print("\n".join(str(out / n) for n in names + videos))


main = cli  # the name earlier versions' instructions used
