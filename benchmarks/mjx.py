"""Full-body benchmark: MJX physics steps per second of the falling scene against CPU MuJoCo; IK and policy query times.

    python benchmarks/mjx.py [--batches 1024 4096 8192] [--steps 500] [--run RUN_DIR] [--out FILE.json]

Throughput: pushed Unplanned falls (the scene, the contact-force readout and the
impulse metric at every step), ``--steps`` steps in one jitted ``lax.scan``,
vmapped over the batch; compile time is reported apart. The same with the
policy's joint-level controller (projection, network, filter, one IK step per
control step) at ``--policy-batch`` (default the largest) when ``--run`` is
given; with ``--filter-variants`` also without the action filter's fallback
and without the filter (what they cost). CPU MuJoCo: one environment stepped
in a Python loop (``mj_step`` alone, and with the same contact-force readout)
through the same pushed falls (the largest batch's first ones: each pushed for
0.1 s, not timed, then ``--steps`` steps, until ``--cpu-steps`` steps are
timed). IK: ``ik.solve`` (60
damped-least-squares iterations) for one target; policy query: projection +
network + filter + the triangle + ``ik.solve``. The scene is the run's
(``--run``) or the quick preset's experiment's (``fallmace.experiment``).

``--random-falls N``: the randomised set (``falls.random_starts``, seed 2018) of N
whole Unplanned falls (1.5 s) in one MJX batch, wall time after its compile,
against CPU MuJoCo on the same starts (``reference.cpu_fall``, one at a time; the
first ``--cpu-falls`` of them timed, the per-fall time scaled to N).
``--finetune-falls N`` (with ``--run``): one fine-tuning iteration
(``body.finetune``: N exploring falls and the updates), timed after its compile.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from fallmace.body import contacts, falls, ik, reference, rollout
from fallmace.body.controllers import PolicyInputs, policy_control, policy_triangle, triangle_state
from fallmace.config import PRESETS, RunConfig
from fallmace.evaluation.compare import median_time
from fallmace.experiment import build_experiment, load_run
from fallmace.infra.runtime import prepare_mjx_process

PUSH_S = 0.1  # the push phase (s), as falls.push_phase


def scenarios(n_stances: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """The benchmark's ``b`` pushed falls: random stances and pushes of 1-8 N (a fixed seed)."""
    rng = np.random.default_rng(0)
    return rng.integers(0, n_stances, b).astype(np.int32), rng.uniform(1.0, 8.0, b).astype(np.float32)


def cpu_pushed_falls(scene, stance: np.ndarray, push: np.ndarray, steps: int, total: int, readout: bool) -> float:
    """CPU MuJoCo steps per second of the same pushed Unplanned falls as the MJX rows, one environment at a time.

    Each fall is reset to its stance, pushed for 0.1 s (``reference.push_cpu``, not timed: the MJX rows start after
    ``falls.push_phase`` too), then stepped ``steps`` times holding the stance's targets (timed), ``readout`` adding
    the per-part contact forces each step; falls follow one another until ``total`` steps are timed.
    """
    m = scene.mj_model
    d = mujoco.MjData(m)
    n_push = int(round(PUSH_S / scene.dt))
    timed, elapsed, i = 0, 0.0, 0
    while timed < total:
        st = int(stance[i % len(stance)])
        mujoco.mj_resetData(m, d)
        d.qpos[:] = scene.stance_qpos[st]
        d.ctrl[:] = scene.stance_ctrl[st]
        mujoco.mj_forward(m, d)
        for _ in range(n_push):
            reference.push_cpu(scene, d, float(push[i % len(push)]))
            mujoco.mj_step(m, d)
        reference.push_cpu(scene, d, 0.0)
        n = min(steps, total - timed)
        t0 = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(m, d)
            if readout:
                contacts.part_forces_cpu(scene, d)
        elapsed += time.perf_counter() - t0
        timed += n
        i += 1
    return total / elapsed


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t0


def throughput_row(controller: str, batch: int, steps: int, fn, *args) -> dict:
    """Time ``fn(*args)`` twice (the first call compiles) and print its steps per second."""
    _, first = _timed(fn, *args)
    _, again = _timed(fn, *args)
    row = {"batch": batch, "controller": controller, "first_call_s": first, "compile_s": first - again, "run_s": again,
           "steps_per_s": batch * steps / again}
    print(f"batch {batch:5d} {controller + ':':22} {row['steps_per_s']:12.0f} steps/s (compile {row['compile_s']:.1f} s)",
          flush=True)
    return row


def random_set_row(scene, n: int, cpu_falls: int) -> dict:
    """The randomised set of ``n`` Unplanned falls in one MJX batch against CPU MuJoCo on the same starts."""
    from fallmace import paper
    from fallmace.config import RandomFallsConfig

    cfg = RandomFallsConfig()
    start = jax.tree.map(np.asarray, falls.random_starts(scene, jax.random.PRNGKey(paper.TEST_SEED), n, cfg))

    def mjx_set():
        sims, _ = falls.push_starts(scene, jax.tree.map(jnp.asarray, start), cfg.push_s_max)
        summary, _ = falls.unplanned_falls(scene, sims)
        return np.asarray(summary.max_window_impulse)

    t0 = time.perf_counter()
    mjx_set()
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    j_mjx = mjx_set()
    wall = time.perf_counter() - t0
    k = min(cpu_falls, n)
    t0 = time.perf_counter()
    j_cpu = [reference.cpu_fall(scene, int(start.stance[i]), float(start.push[i]), float(start.push_s[i]), falls.DURATION_S,
                                start.qpos[i], start.ctrl[i], start.push_offset[i])["max_window_impulse"] for i in range(k)]
    cpu_per_fall = (time.perf_counter() - t0) / k
    row = {"falls": n, "mjx_wall_s": wall, "mjx_first_call_s": first, "cpu_mujoco_s_per_fall": cpu_per_fall,
           "cpu_mujoco_falls_timed": k, "cpu_mujoco_wall_s_scaled": cpu_per_fall * n, "speedup": cpu_per_fall * n / wall,
           "mean_max_impulse_mjx_first": float(np.mean(j_mjx[:k])), "mean_max_impulse_cpu_first": float(np.mean(j_cpu))}
    print(f"randomised set, {n} Unplanned falls of {falls.DURATION_S} s: MJX {wall:.2f} s (first call {first:.1f} s); "
          f"CPU MuJoCo {cpu_per_fall:.2f} s per fall ({k} timed) -> {cpu_per_fall * n:.0f} s: {row['speedup']:.1f}x")
    return row


def finetune_row(run, n: int) -> dict:
    """Wall time of one fine-tuning iteration of ``n`` falls (after its compile) and its falls per second."""
    from fallmace.body import finetune
    from fallmace.config import FINETUNE_LEARNER, FinetuneConfig
    from fallmace.infra import sharding

    exp = run.experiment
    config = FinetuneConfig(run_dir=run.run_dir, learner=dataclasses.replace(FINETUNE_LEARNER, rollouts=n))
    setting = finetune.Setting(scene=exp.body.scene, kin=exp.body.kin, net=exp.net, config=config,
                               mesh=sharding.make_mesh())
    step = finetune.make_iteration(setting)
    ts = finetune.place_state(finetune.init_state(run.params, config), setting.mesh)  # as the iterations return it
    t0 = time.perf_counter()
    ts, m = step(exp.model, ts, jax.random.PRNGKey(0))
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    times = []
    for i in range(2):
        t0 = time.perf_counter()
        ts, m = step(exp.model, ts, jax.random.PRNGKey(i + 1))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    it = min(times)
    print(f"fine-tuning iteration, {n} falls of {config.duration_s} s + {config.critic_updates}+{config.actor_updates} "
          f"updates: {it:.2f} s ({n / it:.1f} falls/s; first call {first:.1f} s)")
    return {"falls": n, "iteration_s": it, "falls_per_s": n / it, "first_call_s": first}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1024, 4096, 8192])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--cpu-steps", type=int, default=3000)
    ap.add_argument("--run", default="", help="a trained run directory: also time the policy's controller")
    ap.add_argument("--policy-batch", type=int, default=0, help="batch of the policy controller's row (default: the largest)")
    ap.add_argument("--cache-dir", default="", help="cache of derived robot data (default: $FALLMACE_CACHE or ~/.cache/fallmace)")
    ap.add_argument("--random-falls", type=int, default=0, help="time the randomised set of this many falls")
    ap.add_argument("--cpu-falls", type=int, default=10, help="CPU MuJoCo falls timed for the randomised set's row")
    ap.add_argument("--filter-variants", action="store_true",
                    help="with --run: also time the policy controller without the action filter's fallback, and without "
                         "the filter")
    ap.add_argument("--finetune-falls", type=int, default=0, help="with --run: time a fine-tuning iteration of this many falls")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    # The robot's experiment: the run's with --run, else the quick preset's (only its robot and MJX scene are used
    # then; its DP tables are the cheapest to build).
    run = load_run(args.run, args.cache_dir or None) if args.run else None
    quick = dataclasses.replace(PRESETS["quick"][1], run=RunConfig(cache_dir=args.cache_dir))
    exp = run.experiment if run else build_experiment(quick)
    spec, scene, kin = exp.spec, exp.body.scene, exp.body.kin
    report = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "steps": args.steps, "rows": []}

    # CPU MuJoCo baseline: the same scene and the same pushed falls (the first of the largest batch), one environment.
    cpu_stance, cpu_push = scenarios(len(spec.stances), max(args.batches))
    report["cpu_mujoco_steps_per_s"] = cpu_pushed_falls(scene, cpu_stance, cpu_push, args.steps, args.cpu_steps, readout=False)
    report["cpu_mujoco_with_readout_steps_per_s"] = cpu_pushed_falls(scene, cpu_stance, cpu_push, args.steps, args.cpu_steps,
                                                                     readout=True)

    def run_unplanned(sims, targets):
        return falls.max_window_impulses(scene, rollout.unplanned, sims, targets, args.steps)

    for b in args.batches:
        stance, push = (jnp.asarray(x) for x in scenarios(len(spec.stances), b))
        sims, _ = falls.push_phase(scene, stance, push)
        sims = jax.device_put(sims)
        targets = jax.device_put(jnp.asarray(scene.stance_ctrl)[stance])
        report["rows"].append(throughput_row("unplanned", b, args.steps, run_unplanned, sims, targets))

    base = jnp.asarray(scene.stance_qpos[2])
    c1, c2 = spec.part_index("r_toe"), spec.part_index("hands")
    target = ik.triple(scene, kin, base, ik.group_values(kin, base) + 0.2, c1, c2)
    solve = jax.jit(lambda t: ik.solve(scene, kin, base, c1, c2, t)[0])
    report["ik_query_ms"] = 1e3 * median_time(lambda: solve(target), 20)
    print(f"IK query (60 iterations, batch 1): {report['ik_query_ms']:.2f} ms (paper 25 ms)")

    if run:
        sims1, _ = falls.push_phase(scene, jnp.asarray([2]), jnp.asarray([6.0]))
        d1 = jax.tree.map(lambda x: x[0], sims1.data)

        def query(data):
            q = policy_triangle(scene, exp.net, exp.model, run.params, data, jnp.int32(spec.stances[2].contact))
            s, part, tri = q.state, q.part, q.triangle
            return ik.solve(scene, kin, base, s.c1, jnp.maximum(part, 0), tri)[0]

        q = jax.jit(query)
        report["policy_query_with_ik_ms"] = 1e3 * median_time(lambda: q(d1), 20)
        print(f"policy query with IK (batch 1): {report['policy_query_with_ik_ms']:.2f} ms (paper 25.8 ms)")
        b = args.policy_batch or max(args.batches)
        stance, push = (jnp.asarray(x) for x in scenarios(len(spec.stances), b))
        sims, _ = falls.push_phase(scene, stance, push)
        cs = jax.vmap(lambda x: triangle_state(kin, x, jnp.zeros(1, jnp.int32), -jnp.ones(1, jnp.int32), jnp.zeros((1, 3))))(
            jnp.asarray(scene.stance_qpos)[stance])
        af = exp.net.action_filter
        variants = [("policy", exp.net)]
        if args.filter_variants:  # what the action filter and its fallback cost the controller
            variants += [("policy, no fallback", exp.net.replace(action_filter=dataclasses.replace(af, fallback=False))),
                         ("policy, no filter",
                          exp.net.replace(action_filter=dataclasses.replace(af, window=0.0, fallback=False)))]
        for name, net in variants:
            inputs = PolicyInputs(net=net, model=exp.model, params=run.params, kin=kin)
            run_policy = lambda s, c, inputs=inputs: falls.max_window_impulses(  # noqa: E731
                scene, policy_control, s, c, args.steps, inputs)
            report["rows"].append(throughput_row(name, b, args.steps, run_policy, sims, cs))
    if args.random_falls:
        report["random_set"] = random_set_row(scene, args.random_falls, args.cpu_falls)
    if run and args.finetune_falls:
        report["finetune"] = finetune_row(run, args.finetune_falls)
    print(f"CPU MuJoCo, one env, the same pushed falls: {report['cpu_mujoco_steps_per_s']:.0f} steps/s "
          f"({report['cpu_mujoco_with_readout_steps_per_s']:.0f} with the readout)")
    best = max(r["steps_per_s"] for r in report["rows"] if r["controller"] == "unplanned")
    print(f"best MJX unplanned throughput / CPU MuJoCo: {best / report['cpu_mujoco_steps_per_s']:.1f}x")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
