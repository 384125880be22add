"""A whole training run on the host: DP experience, the jitted iterations, evaluation, checkpoints, export.

Only this loop crosses back to Python: per iteration it calls the jitted
``learner.iteration`` with ``fold_in(key, iteration)``, so a run is a pure
function of its config and seed and resumes exactly from any checkpoint.
"""

from __future__ import annotations

import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace import paper
from fallmace.config import LearnerConfig, TrainConfig, migrate_run_fields
from fallmace.infra import sharding
from fallmace.infra.checkpoint import CheckpointError, read_checkpoint, read_head
from fallmace.infra.loop import TrainLoop
from fallmace.infra.plots import training_curve
from fallmace.infra.run import CHECKPOINT, PREVIOUS_CHECKPOINT, RunDirectory, RunSpec
from fallmace.learning import learner
from fallmace.learning.checkpoint import export_policy
from fallmace.model.initial import fixed_states, sample_initial_states
from fallmace.planning.planner import experience, load_experience, save_experience

EXPERIENCE = "dp_experience.npz"


@struct.dataclass
class TrainResult:
    """What a training run returns (a pytree: parameters as leaves, the figures as static fields)."""

    params: dict
    """The trained parameters (a leading seed axis when ``seeds`` > 1)."""
    untrained_params: dict
    """The parameters before the first iteration (same layout)."""
    train_s: float = struct.field(pytree_node=False)
    """Wall time of the iterations (s), compilation included, summed over the run's resumes (each checkpoint carries
    the sum so far; the work a kill loses after the last checkpoint is not counted)."""
    first_iteration_s: float | None = struct.field(pytree_node=False)
    """Wall time of the first iteration of this process (s; None if none ran): mostly compilation."""
    dp_eval_reward: float = struct.field(pytree_node=False)
    """The DP's mean reward on the training curve's evaluation states."""
    seed: int = struct.field(pytree_node=False)
    seeds: int = struct.field(pytree_node=False)

    def seed_params(self, i: int = 0, untrained: bool = False) -> dict:
        """The parameters of the ``i``-th seed (the first by default)."""
        p = self.untrained_params if untrained else self.params
        return jax.tree.map(lambda x: x[i], p) if self.seeds > 1 else p


def dp_tuples(run, seed: int, n_tuples: int) -> dict:
    """``n_tuples`` DP transition tuples from N0 (drawn with ``seed``), planning more falls until there are enough."""
    key = jax.random.key(seed)
    parts, have, round_ = [], 0, 0
    while have < n_tuples:
        states, _ = sample_initial_states(run.start, jax.random.fold_in(key, round_), (max(64, int(1.2 * (n_tuples - have))),))
        t = experience(run.planner, states)
        t["fall"] = t["fall"] + round_ * 10**6  # falls of later rounds get distinct indices
        parts.append(t)
        have += len(t["reward"])
        round_ += 1
    tuples = {k: np.concatenate([p[k] for p in parts])[:n_tuples] for k in parts[0]}
    return tuples


def is_writer() -> bool:
    """Only process 0 of a ``jax.distributed`` run writes files (one process: always)."""
    return jax.process_index() == 0


def seed_keys(seed: int, seeds: int) -> jax.Array:
    """The run keys: one for ``seeds`` = 1, else a (seeds,) stack of keys of seed, seed + 1, ..."""
    if seeds == 1:
        return jax.random.key(seed)
    return jnp.stack([jax.random.key(seed + i) for i in range(seeds)])


def initial_state(net, config: LearnerConfig, tuples: dict, key, stacked: bool):
    """The untrained training state of the run key (or, ``stacked``, of each key of a stack: a leading seed axis)."""
    init = lambda k: learner.init_state(net, config, jax.random.fold_in(k, 10**9), tuples)  # noqa: E731
    return jax.vmap(init)(key) if stacked else init(key)


def iteration_key(key, iteration: int, stacked: bool):
    """The key of one iteration: ``fold_in(key, iteration)``, per seed when ``stacked``."""
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None)) if stacked else jax.random.fold_in
    return fold(key, iteration)


MACE_RUN = RunSpec(kind="mace", config_cls=TrainConfig, command="fallmace train", volatile=("run",),
                   resumable=("learner.iterations",),
                   added_later=(("learner.actor_gain", 1.0), ("action_filter.refine_window", 0.0),
                                ("action_filter.refine_n", 5)),
                   migrate=migrate_run_fields)
"""A MACE training run's lifecycle (``infra.run``): ``--resume`` may change only ``--learner.iterations``."""


def train(exp, run: RunDirectory, log=print) -> TrainResult:
    """Train (or, where ``run`` is a resume, continue) the experiment ``exp`` (an ``experiment.Experiment``) in the
    run directory ``run``.

    The learner settings, seed(s) and DP tuple count are ``exp.config``'s. With ``seeds`` > 1, that many
    independent policies (seeds ``seed``, ``seed + 1``, ...; network, exploration and rollouts differ, the DP
    experience is the run's) train in one vmapped run; every state leaf then has a leading seed axis. The
    rollouts and minibatches are sharded over every device (``learner.make_iteration``).
    """
    cfg = exp.config
    config, seed, seeds = cfg.learner, cfg.seed, cfg.seeds
    run_dir, writer = run.path, run.writer
    net, depth = exp.net, exp.depth
    exp_path = run_dir / EXPERIENCE
    if run.resumed and exp_path.is_file():
        tuples, _ = load_experience(exp_path)
    else:
        t0 = time.perf_counter()
        tuples = dp_tuples(exp, seed, cfg.n_tuples)
        if writer:
            save_experience(exp_path, tuples, {"seed": seed, "n_tuples": cfg.n_tuples})
        log(f"DP experience: {len(tuples['reward'])} tuples in {time.perf_counter() - t0:.1f} s -> {exp_path}")

    stacked = seeds > 1
    key = seed_keys(seed, seeds)
    state = initial_state(net, config, tuples, key, stacked)
    untrained = jax.tree.map(np.array, state.params)  # a copy: the iterations donate the state
    history, prior_s = [], 0.0
    if run.resumed:
        state, _, extra = run.load(state)
        history, prior_s = extra.get("history", []), float(extra.get("train_s", 0.0))
        if iteration_of(state) > config.iterations:
            raise CheckpointError(f"{run_dir} is at iteration {iteration_of(state)}, beyond LearnerConfig.iterations "
                                  f"({config.iterations}); pass at least that many")
        log(f"resumed from {run_dir / CHECKPOINT} at iteration {iteration_of(state)}")
    mesh = sharding.global_mesh()
    state = sharding.replicate(state, mesh)
    step_fn = learner.make_iteration(net, exp.model, exp.start, config, depth, mesh, seeds=seeds if stacked else 0)
    evaluate_on_mesh = learner.make_evaluate(net, exp.model, depth, seeds=stacked, mesh=mesh)
    eval_states = fixed_states(exp.start, paper.EVAL_SEED, config.eval_states)
    dp_reward = float(np.mean(exp.planner.falls(eval_states).min_reward))
    done = iteration_of(state)
    if writer:
        kept = run.truncate_metrics(done if run.resumed else 0)
        missing = sorted(set(range(1, done + 1)) - set(kept))
        if missing:
            log(f"warning: {run.metrics_path} lacks the rows of iterations {_ranges(missing)} (written by an earlier "
                f"version's Ctrl-C); they cannot be recovered")
    compile_s = None

    def step(state, it):
        nonlocal compile_s
        t0 = time.perf_counter()
        new, m = step_fn(state, sharding.replicate_key(iteration_key(key, it, stacked), mesh))
        row = {k: float(np.mean(v)) for k, v in m.items()}  # the mean over seeds
        if compile_s is None:
            compile_s = time.perf_counter() - t0
        if (it + 1) % config.eval_every == 0 or it == 0 or it + 1 == config.iterations:
            max_j, min_r = evaluate_on_mesh(*sharding.replicate((new.params, eval_states), mesh))
            per_seed = np.mean(np.asarray(min_r), -1)
            row |= {"eval_reward": float(np.mean(per_seed)), "eval_max_impulse": float(np.mean(max_j))}
            if stacked:
                row["eval_reward_seeds"] = [float(v) for v in per_seed]
        return new, row

    def on_row(row):
        if "eval_reward" in row:
            history.append([row["iteration"], row["eval_reward"]])

    def postfix(row):
        return {"T": f"{row['temperature']:.2f}", "eval": f"{history[-1][1]:.3f}" if history else "-",
                "dp": f"{dp_reward:.3f}"}

    loop = TrainLoop(run, config.iterations, done, config.checkpoint_every, cfg.run.progress, "train", prior_s, log)
    state = loop.run_steps(state, step, extra=lambda: {"history": history}, on_row=on_row, postfix=postfix)
    result = TrainResult(params=jax.tree.map(np.asarray, state.params), untrained_params=untrained,
                         train_s=loop.train_s, first_iteration_s=compile_s, dp_eval_reward=dp_reward, seed=seed,
                         seeds=seeds)
    if writer:
        if stacked:
            for i in range(seeds):
                export_policy(run_dir / f"policy_seed{seed + i}.npz", result.seed_params(i), exp.spec, exp.model, net)
        export_policy(run_dir / "policy.npz", result.seed_params(0), exp.spec, exp.model, net)
        if history:
            h = np.asarray(history)
            label = f"{exp.spec.name}: evaluation reward" + (f" (mean of {seeds} seeds)" if stacked else "")
            training_curve(run_dir / "training_curve.png", h[:, 0], h[:, 1], dp_reward, label)
    return result


def saved_iteration(run_dir: pathlib.Path) -> int | None:
    """The iteration of the run's newest readable checkpoint (its head's counter; the ``iteration`` leaf of one
    written before counters), None if none."""
    for path in (run_dir / CHECKPOINT, run_dir / PREVIOUS_CHECKPOINT):
        try:
            head = read_head(path)
            if head["counter"] is not None:
                return int(head["counter"])
            meta, arrays = read_checkpoint(path)
        except CheckpointError:  # missing or damaged: the next one, as RunDirectory does
            continue
        return int(np.max(arrays[meta["names"].index(".iteration")]))
    return None


def _ranges(values: list[int]) -> str:
    """'1-3, 7' for [1, 2, 3, 7]."""
    out, start = [], values[0]
    for a, b in zip(values, [*values[1:], None]):
        if b != a + 1:
            out.append(f"{start}-{a}" if a != start else str(a))
            start = b
    return ", ".join(out)


def iteration_of(state) -> int:
    """The iteration a (possibly seed-stacked) training state has reached."""
    return int(np.max(np.asarray(state.iteration)))
