"""A whole training run on the host: DP experience, the jitted iterations, evaluation, checkpoints, export.

Only this loop crosses back to Python: per iteration it calls the jitted
``learner.iteration`` with ``fold_in(key, iteration)``, so a run is a pure
function of its config and seed and resumes exactly from any checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from fallmace import dp, learner, mace, sharding
from fallmace.checkpoint import export_policy, load_checkpoint, save_checkpoint
from fallmace.config import LearnerConfig, RepairConfig
from fallmace.initial import sample_initial_states
from fallmace.planner import Planner, experience, save_experience

EVAL_SEED = 2017  # evaluation states of the training curve; training and the DP experience use the run's seed
TEST_SEED = EVAL_SEED + 1  # held-out states of the final comparison (and of eval.py)
CHECKPOINT = "checkpoint.npz"


@dataclasses.dataclass
class Run:
    """What a run needs beyond its config: the robot's model pieces and the planner."""

    spec: object
    model: object
    start: object
    planner: Planner


def dp_tuples(run: Run, seed: int, n_tuples: int) -> dict:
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


def evaluation_states(run: Run, n: int):
    states, _ = sample_initial_states(run.start, jax.random.key(EVAL_SEED), (n,))
    return jax.tree.map(np.asarray, states)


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


def train(run: Run, config: LearnerConfig, seed: int, n_tuples: int, run_dir: pathlib.Path, config_json: dict,
          resume: bool = False, progress: bool = True, log=print, repair: RepairConfig = RepairConfig(), seeds: int = 1) -> dict:
    """Train (or resume) in ``run_dir``; returns the final evaluation summary.

    With ``seeds`` > 1, that many independent policies (seeds ``seed``, ``seed + 1``, ...; network, exploration
    and rollouts differ, the DP experience is the run's) train in one vmapped run; every state leaf then has a
    leading seed axis. The rollouts and minibatches are sharded over every device (``learner.make_iteration``).
    """
    config.validate()
    writer = is_writer()
    if writer:
        run_dir.mkdir(parents=True, exist_ok=True)
    net = mace.make_mace(run.model, run.spec.n_experts, repair)
    depth = dp.longest_path(run.spec.successors) + 1
    exp_path = run_dir / "dp_experience.npz"
    if resume and exp_path.is_file():
        from fallmace.planner import load_experience

        tuples, _ = load_experience(exp_path)
    else:
        t0 = time.perf_counter()
        tuples = dp_tuples(run, seed, n_tuples)
        if writer:
            save_experience(exp_path, tuples, {"seed": seed, "n_tuples": n_tuples})
        log(f"DP experience: {len(tuples['reward'])} tuples in {time.perf_counter() - t0:.1f} s -> {exp_path}")

    stacked = seeds > 1
    key = seed_keys(seed, seeds)
    state = initial_state(net, config, tuples, key, stacked)
    untrained = jax.tree.map(np.array, state.params)  # a copy: the iterations donate the state
    history, ckpt = [], run_dir / CHECKPOINT
    if resume:
        state, extra = load_checkpoint(ckpt, state, config_json)
        history = extra.get("history", [])
        log(f"resumed from {ckpt} at iteration {int(np.max(state.iteration))}")
    mesh = sharding.global_mesh()
    state = sharding.replicate(state, mesh)
    step = learner.make_iteration(net, run.model, run.start, config, depth, mesh, seeds=seeds if stacked else 0)
    evaluate_on_mesh = learner.make_evaluate(net, run.model, depth, seeds=stacked, mesh=mesh)
    evaluate = lambda params, states: evaluate_on_mesh(*sharding.replicate((params, states), mesh))  # noqa: E731
    eval_states = evaluation_states(run, config.eval_states)
    dp_plan = run.planner.plan(eval_states)
    dp_eval = run.planner.replay(eval_states, dp_plan)
    dp_reward = float(np.mean(dp_eval.min_reward))
    metrics_path = run_dir / "metrics.jsonl"

    def checkpoint():
        if writer:
            save_checkpoint(ckpt, state, config_json, {"history": history})

    bar = None
    if progress and writer:
        from tqdm import tqdm

        bar = tqdm(total=config.iterations, initial=iteration_of(state), desc="train", unit="it", dynamic_ncols=True)
    t_start, compile_s = time.perf_counter(), None
    try:
        while iteration_of(state) < config.iterations:
            it = iteration_of(state)
            t0 = time.perf_counter()
            state, m = step(state, sharding.replicate_key(iteration_key(key, it, stacked), mesh))
            m = {k: float(np.mean(v)) for k, v in m.items()}  # the mean over seeds
            if compile_s is None:
                compile_s = time.perf_counter() - t0
            row = {"iteration": it + 1, **m}
            if (it + 1) % config.eval_every == 0 or it == 0 or it + 1 == config.iterations:
                max_j, min_r = evaluate(state.params, eval_states)
                per_seed = np.mean(np.asarray(min_r), -1)
                row |= {"eval_reward": float(np.mean(per_seed)), "eval_max_impulse": float(np.mean(max_j))}
                if stacked:
                    row["eval_reward_seeds"] = [float(v) for v in per_seed]
                history.append([it + 1, row["eval_reward"]])
            if writer:
                with metrics_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
            if bar is not None:
                bar.update(1)
                bar.set_postfix(T=f"{m['temperature']:.2f}", eval=f"{history[-1][1]:.3f}" if history else "-", dp=f"{dp_reward:.3f}")
            if (it + 1) % config.checkpoint_every == 0:
                checkpoint()
    except KeyboardInterrupt:
        checkpoint()
        log(f"\ninterrupted: checkpoint at iteration {iteration_of(state)} in {ckpt}; continue with --resume {run_dir}")
        raise
    finally:
        if bar is not None:
            bar.close()
    checkpoint()
    train_s = time.perf_counter() - t_start
    params = jax.tree.map(np.asarray, state.params)
    if writer:
        if stacked:
            for i in range(seeds):
                export_policy(run_dir / f"policy_seed{seed + i}.npz", jax.tree.map(lambda x: x[i], params), run.spec, run.model, net)
        export_policy(run_dir / "policy.npz", jax.tree.map(lambda x: x[0], params) if stacked else params, run.spec, run.model, net)

        from fallmace.report import training_curve

        if history:
            h = np.asarray(history)
            label = f"{run.spec.name}: evaluation reward" + (f" (mean of {seeds} seeds)" if stacked else "")
            training_curve(run_dir / "training_curve.png", h[:, 0], h[:, 1], dp_reward, label)
    return {"train_s": train_s, "first_iteration_s": compile_s, "dp_eval_reward": dp_reward, "params": state.params,
            "untrained_params": untrained, "net": net, "depth": depth, "evaluate": evaluate, "seeds": seeds, "seed": seed}


def iteration_of(state) -> int:
    """The iteration a (possibly seed-stacked) training state has reached."""
    return int(np.max(np.asarray(state.iteration)))


def test_states(run: Run, n: int):
    """The held-out states of the final comparison (seed EVAL_SEED + 1; the training curve uses EVAL_SEED)."""
    states, _ = sample_initial_states(run.start, jax.random.key(TEST_SEED), (n,))
    return jax.tree.map(np.asarray, states)


def compare(run: Run, result: dict, n: int) -> dict:
    """Policy against DP (and the untrained policy) on ``n`` held-out states of N0: mean reward, mean max impulse,
    win rate. With several seeds the headline figures are the first seed's; ``seeds`` gives every seed's reward
    and their spread."""
    states = test_states(run, n)
    max_j, min_r = (np.asarray(x) for x in result["evaluate"](result["params"], states))
    max_j0, min_r0 = (np.asarray(x) for x in result["evaluate"](result["untrained_params"], states))
    plan = run.planner.plan(states)
    d = run.planner.replay(states, plan)
    dp_r = np.asarray(d.min_reward)
    stacked = min_r.ndim == 2
    first = (lambda x: x[0]) if stacked else (lambda x: x)  # noqa: E731
    pol_r = first(min_r)
    out = {"n_cases": n, "policy_mean_reward": float(pol_r.mean()), "dp_mean_reward": float(dp_r.mean()),
           "policy_mean_max_impulse": float(np.mean(first(max_j))), "dp_mean_max_impulse": float(np.mean(d.max_impulse)),
           "policy_win_rate": float(np.mean(pol_r > dp_r + 1e-6)),
           "untrained_mean_reward": float(np.mean(first(min_r0))), "untrained_mean_max_impulse": float(np.mean(first(max_j0)))}
    if stacked:
        per = min_r.mean(-1)
        out["seeds"] = {"seeds": [result["seed"] + i for i in range(len(per))], "policy_mean_reward": [float(v) for v in per],
                        "policy_mean_max_impulse": [float(v) for v in max_j.mean(-1)],
                        "policy_win_rate": [float(v) for v in np.mean(min_r > dp_r + 1e-6, -1)],
                        "mean": float(per.mean()), "std": float(per.std(ddof=1)), "min": float(per.min()), "max": float(per.max())}
    return out
