"""Fine-tuning the MACE policy on full-body falls: Algorithm 1 with batched MJX falls as the simulator.

Each iteration pushes ``falls`` robots (a random stance and push each), lets the
exploring policy (Boltzmann expert choice, Gaussian action noise;
``controllers.policy_control``) control them through the IK, and turns every
fall into transitions of the abstract MDP from what MJX measured
(``measured_transitions``): the state the policy was queried on, its part and
action, the reward 1 / (1 + j) of the measured 20 ms impulse of the contact it
prepared, and the state projected at the next contact, where it is queried
again. Those go into a replay buffer and the same critic and actor updates as
the abstract training (``learner.update``) learn from them. The batch is
sharded over the devices like the rest.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.body import falls, rollout
from fallmace.body.controllers import PolicyInputs, policy_control, triangle_state
from fallmace.body.events import ContactLog, Prediction
from fallmace.body.scene import Scene
from fallmace.config import FinetuneConfig, migrate_finetune
from fallmace.infra import sharding
from fallmace.infra.loop import TrainLoop
from fallmace.infra.plots import finetune_curve
from fallmace.infra.run import RunDirectory, RunSpec
from fallmace.learning import learner, mace
from fallmace.learning.checkpoint import export_policy
from fallmace.model.abstract import FallModel, reward
from fallmace.model.fall import Transitions


def measured_transitions(log: ContactLog, pred: Prediction, tumbled=None, tumble_impulse: float = 0.0) -> Transitions:
    """A batch of full-body falls (batch-major (B, E) logs and predictions) as time-major (E, B) transitions.

    Planned contact k is the fall's k-th contact. Its reward is that of the impulse measured from its touch to the
    next contact; the last planned contact of a fall also takes every later contact's (the head landing after the
    hands it planned is its outcome), and a planned contact that never came takes none (the fall stopped before).
    Its next state is the robot projected at that touch, pivoting on whatever part landed; the last planned contact
    ends the fall (done). Where a fall ``tumbled`` (B,) over the head, its last planned contact counts at least
    ``tumble_impulse`` (N s): the abstract model cannot see that failure, the reward must."""
    planned = pred.part >= 0
    e = jnp.arange(planned.shape[1])
    happened = e[None] < log.n[:, None]
    last = planned & ~jnp.concatenate([planned[:, 1:], jnp.zeros_like(planned[:, :1])], 1)
    j = jnp.where(happened, log.impulse, 0.0)
    rest = jax.lax.cummax(j, axis=1, reverse=True)  # the largest impulse of this contact and every later one
    j = jnp.where(last, rest, j)
    if tumbled is not None:
        j = jnp.where(last & tumbled[:, None], jnp.maximum(j, tumble_impulse), j)
    nxt = jax.tree.map(lambda m, b: jnp.where(happened, m, b), log.at_touch, pred.before)
    time_major = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    return Transitions(s=jax.tree.map(time_major, pred.before), action=time_major(pred.action),
                       part=time_major(jnp.maximum(pred.part, 0)), reward=time_major(reward(j)),
                       next=jax.tree.map(time_major, nxt), done=time_major(last | ~happened), valid=time_major(planned))


def policy_rollouts(scene: Scene, inputs: PolicyInputs, start: falls.Starts, keys, hold_s: float, n_steps: int):
    """Push falls from ``start`` (held ``hold_s`` s) and run them on under the policy of ``inputs`` for ``n_steps``
    steps, each controller state with its key of ``keys``: (sims, controller states)."""
    sims, _ = falls.push_starts(scene, start, hold_s)
    one = lambda b, k: triangle_state(inputs.kin, b, jnp.zeros(1, jnp.int32), -jnp.ones(1, jnp.int32), jnp.zeros((1, 3)), k)  # noqa: E731
    cs = jax.vmap(one)(sims.qpos0, keys)
    run = lambda s, c: rollout.simulate(scene, policy_control, s, c, n_steps, inputs=inputs)[:2]  # noqa: E731
    return jax.vmap(run)(sims, cs)


def steps_after(scene: Scene, duration_s: float, hold_s: float) -> int:
    """Steps from the end of the push phase (``hold_s``) to ``duration_s`` after the push began."""
    return max(1, int(round((duration_s - hold_s) / scene.dt)))


def init_state(params: dict, config: FinetuneConfig) -> learner.TrainState:
    """The fine-tuning state from trained parameters: fresh optimisers and an empty buffer."""
    lc = config.learner
    opt = learner.optimizer(lc)
    params = jax.tree.map(jnp.asarray, params)
    ts = learner.TrainState(params=params, target_critic=params["critic"], critic_opt=opt.init(params["critic"]),
                            actor_opt=opt.init(params["actor"]), buffer=learner.empty_buffer(lc.buffer_size),
                            critic_steps=jnp.int32(0), iteration=jnp.int32(0))
    return jax.tree.map(jnp.copy, ts)  # every leaf its own buffer: the iterations donate the state


@struct.dataclass
class Setting:
    """The static part of a fine-tuning iteration (bound by ``make_iteration`` with ``functools.partial``, never
    traced)."""

    scene: Scene = struct.field(pytree_node=False)
    kin: object = struct.field(pytree_node=False)
    net: mace.MACE = struct.field(pytree_node=False)
    config: FinetuneConfig = struct.field(pytree_node=False)
    mesh: object = struct.field(pytree_node=False)


def iteration(setting: Setting, model: FallModel, ts: learner.TrainState, key, start: falls.Starts | None = None):
    """One fine-tuning iteration: ``config.learner.rollouts`` exploring full-body falls (fresh randomised starts, or ``start``,
    (falls,) of them), then the critic and actor updates. Returns (state, metrics)."""
    cfg, scene, mesh = setting.config, setting.scene, setting.mesh
    lc, n_falls = cfg.learner, cfg.learner.rollouts
    k_sc, k_roll, k_critic, k_actor = jax.random.split(key, 4)
    size = sharding.padded_size(n_falls, mesh)
    start = falls.random_starts(scene, k_sc, n_falls, cfg.random) if start is None else start
    start = sharding.constrain_batch(sharding.pad_batch(start, size), mesh)
    keys = sharding.constrain_batch(jax.random.split(k_roll, size), mesh)
    inputs = PolicyInputs(net=setting.net, model=model, params=ts.params, kin=setting.kin,
                          temperature=jnp.float32(lc.temperature_start), noise=lc.action_noise, settle=cfg.settle)
    hold = cfg.random.push_s_max
    sims, cs = policy_rollouts(scene, inputs, start, keys, hold, steps_after(scene, cfg.duration_s, hold))
    tr = measured_transitions(sims.log, cs.pred, rollout.tumbled(sims.max_tilt), cfg.tumble_impulse)
    real = jnp.arange(size) < n_falls
    new, metrics = learner.update(setting.net, model, lc, mesh, ts, tr.replace(valid=tr.valid & real[None]),
                                  k_critic, k_actor)
    w = real.astype(jnp.float32) / n_falls
    metrics = {"rollout_max_impulse": (w * sims.meter.max_window).sum(),
               "rollout_tumbles": (w * rollout.tumbled(sims.max_tilt)).sum(),
               "rollout_transitions": (tr.valid & real[None]).sum()} | metrics
    return new, metrics


def make_iteration(setting: Setting):
    """The jitted iteration: (abstract model, state, key[, starts]) -> (state, metrics), replicated over the setting's
    mesh."""
    return jax.jit(functools.partial(iteration, setting), donate_argnums=(1,),
                   out_shardings=sharding.replicated(setting.mesh))


def place_state(ts: learner.TrainState, mesh) -> learner.TrainState:
    """The state replicated over ``mesh``, as the iterations return it: the iteration and the validation rollout then
    compile once for the whole run, not again when the first iteration's output comes back."""
    return jax.device_put(ts, sharding.replicated(mesh))


def greedy_max_impulses(scene: Scene, kin, net, model, params, sims, duration_s: float, settle: str = "stance"):
    """(B,) measured max impulse and (B,) tumble flags of the greedy policy on pushed falls ``sims``."""
    summary, _ = falls.policy_falls(scene, kin, net, model, params, sims, settle, duration_s=duration_s)
    return summary.max_window_impulse, summary.tumbled


# ----------------------------------------------------------------------------- the run

CHECKPOINT = "finetune_checkpoint.npz"
METRICS = "finetune_metrics.jsonl"
SUMMARY = "finetune_summary.json"


def validation_starts(scene: Scene, config: FinetuneConfig) -> falls.Starts:
    """The fixed validation falls' starts (drawn with ``config.seed + 1``), numpy."""
    start = falls.random_starts(scene, jax.random.PRNGKey(config.seed + 1), config.eval_falls, config.random)
    return jax.tree.map(np.asarray, start)


def validation_falls(scene: Scene, config: FinetuneConfig, mesh):
    """The fixed validation falls, pushed and sharded: (sims, real count)."""
    start, n = sharding.put_batch(validation_starts(scene, config), mesh)
    sims, _ = falls.push_starts(scene, start, config.random.push_s_max)
    return sims, n


FINETUNE_RUN = RunSpec(kind="finetune", config_cls=FinetuneConfig, command="fallmace finetune",
                       volatile=("run_dir", "out", "resume", "progress"), resumable=("learner.iterations",),
                       run_flags=("resume", "progress"),
                       location=("run_dir", "out"), config_file="finetune.json", checkpoint=CHECKPOINT,
                       previous_checkpoint="finetune_checkpoint.prev.npz", metrics=METRICS, summary=SUMMARY,
                       migrate=migrate_finetune)
"""A fine-tuning run's lifecycle (``infra.run``); its files sit beside the source run's config.json (the run
directory is one that eval.py reads), so they carry a ``finetune`` prefix."""


def run_finetune(trained, config: FinetuneConfig, run: RunDirectory, log=print) -> dict:
    """Fine-tune ``trained``'s policy (an ``experiment.TrainedRun``) as ``config`` says, in the run directory ``run``:
    metrics, checkpoints (resumable), the best policy on the validation falls as ``policy.npz`` (rewritten whenever
    it changes), a curve and a summary."""
    exp, body = trained.experiment, trained.experiment.body
    scene, kin, net, model = body.scene, body.kin, exp.net, exp.model
    out = run.path
    mesh = sharding.make_mesh()
    step_fn = make_iteration(Setting(scene=scene, kin=kin, net=net, config=config, mesh=mesh))
    pushed = {}  # the validation falls, pushed when first needed (a finished run's resume needs none)
    # Train on the validation falls themselves (fresh exploration each iteration), or on fresh randomised falls.
    fixed = (jax.tree.map(jnp.asarray, validation_starts(scene, config)),) if config.fixed_falls else ()

    def validate(params) -> tuple[float, float]:
        if not pushed:
            pushed["sims"], pushed["n"] = validation_falls(scene, config, mesh)
        j, tumbles = greedy_max_impulses(scene, kin, net, model, params, pushed["sims"], config.duration_s, config.settle)
        n = pushed["n"]
        return float(np.mean(np.asarray(j)[:n])), float(np.mean(np.asarray(tumbles)[:n]))

    ts = init_state(trained.params, config)
    state = (ts, jax.tree.map(np.asarray, ts.params))  # the training state and the best parameters so far
    prior_s = 0.0
    if run.resumed:  # the starting policy's validation figures come from the checkpoint
        state, _, extra = run.load(state)
        best = extra["best"]
        start_score, start_tumbles = extra["start"]
        prior_s = float(extra.get("train_s", 0.0))
        log(f"resumed from {out / CHECKPOINT} at iteration {int(state[0].iteration)}")
    state = (place_state(state[0], mesh), state[1])
    if not run.resumed:
        start_score, start_tumbles = validate(state[0].params)
        best = {"score": start_score, "tumbles": start_tumbles, "iteration": 0}
        run.append_metrics({"iteration": 0, "validation_max_impulse": start_score, "validation_tumbles": start_tumbles})
    run.truncate_metrics(int(state[0].iteration))
    first_s = None

    def step(state, it):
        nonlocal best, first_s
        ts, best_params = state
        t0 = time.perf_counter()
        ts, m = step_fn(model, ts, jax.random.fold_in(jax.random.PRNGKey(config.seed), it), *fixed)
        row = {k: float(v) for k, v in m.items()}
        first_s = time.perf_counter() - t0 if first_s is None else first_s
        if (it + 1) % config.learner.eval_every == 0 or it + 1 == config.learner.iterations:
            score, tumbles = validate(ts.params)
            row |= {"validation_max_impulse": score, "validation_tumbles": tumbles}
            if (tumbles, score) < (best["tumbles"], best["score"]):  # fewer tumbles first, then the impulse
                best = {"score": score, "tumbles": tumbles, "iteration": it + 1}
                best_params = jax.tree.map(np.asarray, ts.params)
                # Written at once: a run stopped by a time limit (or killed) still leaves its kept policy.
                export_policy(out / "policy.npz", best_params, exp.spec, model, net)
        return (ts, best_params), row

    loop = TrainLoop(run, config.learner.iterations, int(state[0].iteration), config.learner.checkpoint_every, config.progress,
                     "finetune", prior_s, log)
    state = loop.run_steps(state, step, extra=lambda: {"best": best, "start": [start_score, start_tumbles]},
                           postfix=lambda row: {"falls": f"{row['rollout_max_impulse']:.3f}", "best": f"{best['score']:.3f}"})
    export_policy(out / "policy.npz", state[1], exp.spec, model, net)
    rows = run.rows()
    curve = [(r["iteration"], r["validation_max_impulse"]) for r in rows if "validation_max_impulse" in r]
    finetune_curve(out / "finetune_curve.png", [c[0] for c in curve], [c[1] for c in curve], start_score,
                   f"{exp.spec.name}: {config.eval_falls} validation falls in MJX")
    summary = {"start_validation_max_impulse": start_score, "start_validation_tumbles": start_tumbles,
               "best_validation_max_impulse": best["score"], "best_validation_tumbles": best["tumbles"],
               "best_iteration": best["iteration"], "iterations": config.learner.iterations,
               "falls_per_iteration": config.learner.rollouts,
               "finetune_s": loop.train_s, "first_iteration_s": first_s,
               "device": jax.devices()[0].device_kind, "devices": jax.device_count()}
    run.write_summary(summary)
    return summary
