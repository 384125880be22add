"""A whole training run on the host: DP experience, the jitted iterations, evaluation, checkpoints, export.

Only this loop crosses back to Python: per iteration it calls the jitted
``learner.iteration`` with ``fold_in(key, iteration)``, so a run is a pure
function of its config and seed and resumes exactly from any checkpoint.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace import paper
from fallmace.config import RESUMABLE, LearnerConfig
from fallmace.infra import sharding
from fallmace.infra.plots import training_curve
from fallmace.infra.storage import atomic_write
from fallmace.learning import learner
from fallmace.learning.checkpoint import CheckpointError, CorruptCheckpoint, export_policy, load_checkpoint, save_checkpoint
from fallmace.model.initial import fixed_states, sample_initial_states
from fallmace.planning.planner import experience, load_experience, save_experience

CHECKPOINT = "checkpoint.npz"
PREVIOUS_CHECKPOINT = "checkpoint.prev.npz"
"""The checkpoint before the last one: the resume falls back on it when the newest is missing or damaged."""
METRICS = "metrics.jsonl"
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


def train(exp, run_dir: pathlib.Path, resume: bool = False, progress: bool = True, log=print) -> TrainResult:
    """Train (or resume) the experiment ``exp`` (an ``experiment.Experiment``) in ``run_dir``.

    The learner settings, seed(s) and DP tuple count are ``exp.config``'s. With ``seeds`` > 1, that many
    independent policies (seeds ``seed``, ``seed + 1``, ...; network, exploration and rollouts differ, the DP
    experience is the run's) train in one vmapped run; every state leaf then has a leading seed axis. The
    rollouts and minibatches are sharded over every device (``learner.make_iteration``).
    """
    cfg = exp.config
    config, seed, seeds = cfg.learner, cfg.seed, cfg.seeds
    config_json = cfg.identity()
    writer = is_writer()
    if writer:
        run_dir.mkdir(parents=True, exist_ok=True)
    net, depth = exp.net, exp.depth
    exp_path = run_dir / EXPERIENCE
    if resume and exp_path.is_file():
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
    history, ckpt, prior_s = [], run_dir / CHECKPOINT, 0.0
    if resume:
        state, extra, path = load_latest_checkpoint(run_dir, state, config_json, log)
        history, prior_s = extra.get("history", []), float(extra.get("train_s", 0.0))
        if iteration_of(state) > config.iterations:
            raise CheckpointError(f"{path} is at iteration {iteration_of(state)}, beyond LearnerConfig.iterations "
                                  f"({config.iterations}); pass at least that many")
        if path != ckpt and writer:  # the newest is damaged or missing: the previous one becomes the newest
            os.replace(path, ckpt)
        log(f"resumed from {path} at iteration {iteration_of(state)}")
    mesh = sharding.global_mesh()
    state = sharding.replicate(state, mesh)
    step = learner.make_iteration(net, exp.model, exp.start, config, depth, mesh, seeds=seeds if stacked else 0)
    evaluate_on_mesh = learner.make_evaluate(net, exp.model, depth, seeds=stacked, mesh=mesh)
    eval_states = fixed_states(exp.start, paper.EVAL_SEED, config.eval_states)
    dp_reward = float(np.mean(exp.planner.falls(eval_states).min_reward))
    metrics_path = run_dir / METRICS
    saved = iteration_of(state) if resume else -1  # the iteration of the newest checkpoint on disk
    if writer:
        kept = truncate_metrics(metrics_path, saved if resume else 0)
        missing = sorted(set(range(1, iteration_of(state) + 1)) - set(kept))
        if missing:
            log(f"warning: {metrics_path} lacks the rows of iterations {_ranges(missing)} (written by an earlier "
                f"version's Ctrl-C); they cannot be recovered")

    def checkpoint():
        nonlocal saved
        if writer and iteration_of(state) != saved:
            extra = {"history": history, "train_s": prior_s + time.perf_counter() - t_start}
            save_rotating(run_dir, state, config_json, extra)
        saved = iteration_of(state)

    bar = None
    if progress and writer:
        from tqdm import tqdm

        bar = tqdm(total=config.iterations, initial=iteration_of(state), desc="train", unit="it", dynamic_ncols=True)
    t_start, compile_s = time.perf_counter(), None
    logged = iteration_of(state)  # the iteration of the last row in metrics.jsonl; the state is that iteration's
    interrupt = DeferredInterrupt()
    try:
        while logged < config.iterations:
            it = logged
            t0 = time.perf_counter()
            new, m = step(state, sharding.replicate_key(iteration_key(key, it, stacked), mesh))
            m = {k: float(np.mean(v)) for k, v in m.items()}  # the mean over seeds
            if compile_s is None:
                compile_s = time.perf_counter() - t0
            row = {"iteration": it + 1, **m}
            if (it + 1) % config.eval_every == 0 or it == 0 or it + 1 == config.iterations:
                max_j, min_r = evaluate_on_mesh(*sharding.replicate((new.params, eval_states), mesh))
                per_seed = np.mean(np.asarray(min_r), -1)
                row |= {"eval_reward": float(np.mean(per_seed)), "eval_max_impulse": float(np.mean(max_j))}
                if stacked:
                    row["eval_reward_seeds"] = [float(v) for v in per_seed]
            if writer:
                with metrics_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
            state, logged = new, it + 1
            if "eval_reward" in row:
                history.append([it + 1, row["eval_reward"]])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(T=f"{m['temperature']:.2f}", eval=f"{history[-1][1]:.3f}" if history else "-",
                                dp=f"{dp_reward:.3f}")
            if (it + 1) % config.checkpoint_every == 0:
                checkpoint()
            if interrupt.requested:
                raise KeyboardInterrupt
    except KeyboardInterrupt:
        try:  # the state of the last logged iteration, unless a second Ctrl-C came while a step consumed it
            checkpoint()
            log(f"\ninterrupted: checkpoint at iteration {saved} in {ckpt}; continue with --resume {run_dir}")
        except RuntimeError:
            log(f"\ninterrupted mid-iteration: --resume {run_dir} continues from the last checkpoint")
        raise
    finally:
        interrupt.restore()
        if bar is not None:
            bar.close()
    checkpoint()
    train_s = prior_s + time.perf_counter() - t_start
    result = TrainResult(params=jax.tree.map(np.asarray, state.params), untrained_params=untrained, train_s=train_s,
                         first_iteration_s=compile_s, dp_eval_reward=dp_reward, seed=seed, seeds=seeds)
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


class DeferredInterrupt:
    """While installed (from construction to ``restore``), a first Ctrl-C (SIGINT) only sets ``requested``: the loop
    finishes the iteration, logs its row, checkpoints and stops there, so the checkpoint and ``metrics.jsonl`` agree. A
    second Ctrl-C interrupts at once. Where SIGINT has another handler, or is ignored, or off the main thread (where
    signals cannot be handled), it does nothing."""

    def __init__(self):
        self.requested = False
        self._old = None
        main = threading.current_thread() is threading.main_thread()
        if main and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._old = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def restore(self) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None


def save_rotating(run_dir: pathlib.Path, state, config: dict, extra: dict) -> None:
    """Write ``CHECKPOINT``, keeping the one it replaces as ``PREVIOUS_CHECKPOINT`` (a kill between the two renames
    leaves the previous one alone, which ``load_latest_checkpoint`` then uses)."""
    ckpt = run_dir / CHECKPOINT
    if ckpt.is_file():
        os.replace(ckpt, run_dir / PREVIOUS_CHECKPOINT)
    save_checkpoint(ckpt, state, config, extra)


def load_latest_checkpoint(run_dir: pathlib.Path, template, config: dict, log=print) -> tuple[object, dict, pathlib.Path]:
    """(state, extra, path) of the run's newest readable checkpoint: ``CHECKPOINT``, or, when it is missing or damaged,
    ``PREVIOUS_CHECKPOINT`` (said with a message). A checkpoint of another configuration (``RESUMABLE`` aside) is
    refused, not passed over; no checkpoint at all is refused with what to do."""
    paths = [run_dir / CHECKPOINT, run_dir / PREVIOUS_CHECKPOINT]
    if not any(p.is_file() for p in paths):
        raise CheckpointError(f"{run_dir} holds no checkpoint ({CHECKPOINT}): the run stopped before its first one; "
                              f"start it again without --resume")
    problems = []
    for path in paths:
        if not path.is_file():
            problems.append(f"{path} is missing")
            continue
        try:
            state, extra = load_checkpoint(path, template, config, ignore=RESUMABLE)
        except CorruptCheckpoint as e:
            problems.append(str(e))
            continue
        if problems:
            log(f"{problems[0]}; resuming from the previous checkpoint {path}")
        return state, extra, path
    raise CorruptCheckpoint("; ".join(problems))


def saved_iteration(run_dir: pathlib.Path) -> int | None:
    """The iteration of the run's newest readable checkpoint (its ``iteration`` leaf alone is read), None if none."""
    for path in (run_dir / CHECKPOINT, run_dir / PREVIOUS_CHECKPOINT):
        try:
            with np.load(path, allow_pickle=False) as z:
                names = json.loads(str(z["__meta__"]))["names"]
                return int(np.max(z[f"leaf{names.index('.iteration')}"]))
        except Exception:  # noqa: BLE001 - missing or damaged: the next one, as load_latest_checkpoint does
            continue
    return None


def truncate_metrics(path: pathlib.Path, iteration: int) -> list[int]:
    """Keep the rows of ``metrics.jsonl`` up to ``iteration`` (the checkpoint's; 0 for a fresh start, which keeps only
    an iteration-0 row: fine-tuning's starting validation), each iteration's first: after a crash a resume repeats
    the later iterations, and their rows must not appear twice. A torn line is dropped too. Returns the iterations kept."""
    if not path.is_file():
        return []
    kept, lines = [], []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        it = row.get("iteration") if isinstance(row, dict) else None
        if isinstance(it, int) and 0 <= it <= iteration and it not in kept:
            kept.append(it)
            lines.append(line)
    atomic_write(path, lambda f: f.write("".join(k + "\n" for k in lines).encode()))
    return kept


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
