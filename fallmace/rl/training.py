"""A PPO run of the fall environment: the run directory, the metrics log, checkpoints and the numpy export.

``run_ppo`` trains as ``PPOConfig`` says and writes, in the run directory
(``infra.run``'s lifecycle): config.json (the resolved config), metrics.jsonl
(row 0 the starting policy and Unplanned, then one row per evaluation),
checkpoint.npz (the training state after the last evaluation),
joint_policy.npz (the deterministic policy for ``fallmace.deploy.joint_policy``),
training_curve.png and summary.json. A resume continues from the checkpoint
for the steps that are left.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp

from fallmace.body.scene import make_scene
from fallmace.config import FALL_COST_FIELDS, LEGACY_PHYSICS, DynamicsConfig, FallCostConfig, migrate_run_fields, nest_fields
from fallmace.deploy.joint_policy import JOINT_POLICY_FORMAT, JointPolicy
from fallmace.infra.checkpoint import CheckpointError, read_checkpoint, restore
from fallmace.infra.export_format import export_writer
from fallmace.infra.loop import TrainLoop
from fallmace.infra.run import CHECKPOINT, METRICS, RunDirectory, RunSpec
from fallmace.infra.storage import atomic_write
from fallmace.model.robot import load_robot
from fallmace.rl import jaxppo, ppo
from fallmace.rl.config import CurriculumConfig, EnvConfig, PPOConfig
from fallmace.rl.env import FallEnv

EXPORT = "joint_policy.npz"
__all__ = ["CHECKPOINT", "EXPORT", "METRICS", "PPO_RUN", "export", "initial_state", "run_ppo"]


def make_env(cfg: PPOConfig) -> FallEnv:
    scene = make_scene(load_robot(cfg.robot), cfg.env.physics)
    scene.check_batch(max(cfg.num_envs, cfg.num_eval_envs))
    return FallEnv(scene, cfg.env)


def export(path: pathlib.Path, env: FallEnv, params, obs_clip: float | None = jaxppo.OBS_CLIP) -> None:
    """The deterministic policy (``ppo.export_arrays``) and what a robot needs to run it, in one ``.npz``;
    ``obs_clip``: the bound of the normalised observation (None: unclipped, Brax's trainer)."""
    arrays = ppo.export_arrays(params)
    m = env.scene.mj_model
    meta = {"format": JOINT_POLICY_FORMAT, "robot": env.scene.spec.name, "observation_size": env.observation_size,
            "action_size": env.action_size, "n_layers": sum(k.startswith("w") for k in arrays), "obs_clip": obs_clip,
            "action_scale": env.config.action_scale, "control_hz": env.config.control_hz,
            "horizon_s": env.config.duration_s, "filter_tau_s": env.config.filter_tau,
            "landing_parts": landing_parts(env.scene, env.feet),
            "feet": [env.scene.spec.part_names[i] for i in env.feet],
            "actuators": [m.actuator(i).name for i in range(m.nu)], "ctrl_range": m.actuator_ctrlrange.tolist()}
    atomic_write(path, export_writer(arrays, meta))


def landing_parts(scene, feet) -> list[int]:
    """The body parts (indices, the observation's contact one-hot) whose contact means the robot has landed: all but
    the feet ``feet`` (``env.feet_parts``) and the parts that are pivots only (the BioloidGP's knees, elbows, hands
    and head; not its toes)."""
    feet = {int(i) for i in feet}
    return [i for i, p in enumerate(scene.spec.parts) if i not in feet and not p.pivot_only]


def migrate_ppo(data: dict) -> dict:
    """A PPO config (JSON) written before ``EnvConfig.cost`` and ``PPOConfig.run`` (2026-12-24): its cost fields
    moved into ``env.cost``, its run fields into ``run``."""
    if isinstance(data, dict) and isinstance(data.get("env"), dict):
        data = data | {"env": nest_fields(data["env"], FALL_COST_FIELDS, "cost")}
    return migrate_run_fields(data)


PPO_RUN = RunSpec(
    kind="ppo", config_cls=PPOConfig, command="fallmace ppo",
    volatile=("run", "init_from"),
    added_later=tuple((f"env.cost.{k}", getattr(FallCostConfig(), k)) for k in FALL_COST_FIELDS)
    + (("env.filter_tau", EnvConfig().filter_tau), ("value_warmup_steps", PPOConfig().value_warmup_steps),
       ("run.resume", ""), ("env.physics", dataclasses.asdict(LEGACY_PHYSICS)),
       ("env.dynamics", dataclasses.asdict(DynamicsConfig())), ("env.obs_noise", EnvConfig().obs_noise),
       ("env.curriculum", dataclasses.asdict(CurriculumConfig())), ("env.curriculum.filter_start", 1.0)),
    migrate=migrate_ppo)
"""A PPO run's lifecycle (``infra.run``). Its identity leaves out ``init_from`` (a resume goes on from its own
checkpoint) and the fields added after runs were made, at their defaults. A resume changes nothing: the evaluation
grid is the run's."""
EXPORT_NORMALIZER_COUNT = 1e7
"""The observation count a normaliser read from an export (mean and std only) starts with: the weight of what the
exported run saw, so that the fine-tuning's first observations move it little."""


def _template(env: FallEnv, cfg: PPOConfig):
    """The pytree a checkpoint of ``cfg``'s trainer restores into."""
    if cfg.trainer == "brax":
        return ppo.init_params(env, cfg, jax.random.PRNGKey(0))
    return jaxppo.init_state(env, cfg, jax.random.PRNGKey(0))


def initial_state(env: FallEnv, cfg: PPOConfig) -> jaxppo.TrainState:
    """The start of a run that ``cfg.init_from`` names, with a fresh optimiser, step 0 and ``cfg.seed``'s key: a run
    directory's checkpointed policy, value and normaliser, or an export's policy and normaliser with a fresh value;
    refused if the file is unreadable or its networks, action scale or control rate differ from this run's."""
    src = pathlib.Path(cfg.init_from)
    fresh = jaxppo.init_state(env, cfg, jax.random.PRNGKey(cfg.seed))
    if src.is_file():
        saved = _state_of_export(env, fresh, src)
    else:
        try:
            head, arrays = read_checkpoint(src / CHECKPOINT)
            if head["identity"].get("trainer", "jax") != "jax":
                raise CheckpointError("a checkpoint of the brax trainer; needs jax")
            saved, _, _ = restore(src / CHECKPOINT, head, arrays, fresh)
        except CheckpointError as e:  # any unreadable or mismatched file is refused alike
            raise ValueError(f"init_from {src}: {CHECKPOINT} is missing, corrupt or of other network sizes ({e}); "
                             f"a run of an earlier version: pass its {EXPORT} instead") from e
    shapes = jax.tree.map(lambda x: getattr(x, "shape", ()), (saved.policy, saved.value, saved.normalizer))
    if shapes != jax.tree.map(lambda x: getattr(x, "shape", ()), (fresh.policy, fresh.value, fresh.normalizer)):
        raise ValueError(f"init_from {src}: its networks or observation size differ from this run's")
    return fresh.replace(policy=saved.policy, value=saved.value, normalizer=saved.normalizer)


def _state_of_export(env: FallEnv, fresh: jaxppo.TrainState, path: pathlib.Path) -> jaxppo.TrainState:
    """``fresh`` with the policy layers and the normaliser of the joint-policy export ``path`` (its value stays
    fresh; the normaliser counts ``EXPORT_NORMALIZER_COUNT`` observations)."""
    try:
        policy = JointPolicy.load(path)
    except ValueError as e:
        raise ValueError(f"init_from {path}: {e}") from e
    wanted = {"action_scale": env.config.action_scale, "control_hz": env.config.control_hz,
              "obs_clip": jaxppo.OBS_CLIP, "observation_size": env.observation_size, "action_size": env.action_size}
    for k, v in wanted.items():
        if policy.meta.get(k) != v:
            raise ValueError(f"init_from {path}: the export's {k} is {policy.meta.get(k)!r}, this run's {v!r}")
    names = ppo.layer_names(fresh.policy["params"])
    if len(names) != len(policy.layers):
        raise ValueError(f"init_from {path}: its networks or observation size differ from this run's "
                         f"({len(policy.layers)} layers, this run {len(names)})")
    layers = {name: {"kernel": jnp.asarray(w, jnp.float32), "bias": jnp.asarray(b, jnp.float32)}
              for name, (w, b) in zip(names, policy.layers)}
    std = jnp.asarray(policy.std, jnp.float32)
    count = jnp.float32(EXPORT_NORMALIZER_COUNT)
    normalizer = jaxppo.Normalizer(count=count, mean=jnp.asarray(policy.mean, jnp.float32),
                                   summed_var=std**2 * count, std=std)
    return fresh.replace(policy={**fresh.policy, "params": layers}, normalizer=normalizer)


def run_ppo(cfg: PPOConfig, run: RunDirectory, log=print, trainer=None) -> dict:
    """Train (or, where ``run`` is a resume, continue) the run in ``run``; returns the summary (also written to
    summary.json). ``trainer``: a ``jaxppo.Trainer`` of ``cfg`` to reuse (its compiled functions; the jax trainer
    only)."""
    env = make_env(cfg) if trainer is None else trainer.env
    if cfg.trainer == "brax":
        return _run_brax(cfg, env, run, log)
    trainer = jaxppo.Trainer(env, cfg) if trainer is None else trainer
    if trainer.env is not env or trainer.cfg != cfg:
        raise ValueError("run_ppo: the trainer was built for another environment or configuration")
    done, prior_s = 0, 0.0
    if run.resumed:
        ts, done, extra = run.load(_template(env, cfg))
        prior_s = float(extra.get("train_s", 0.0))
    else:
        ts = initial_state(env, cfg) if cfg.init_from else jaxppo.init_state(env, cfg, jax.random.PRNGKey(cfg.seed))
    run.truncate_metrics(done)
    starts = trainer.eval_starts()
    loop = TrainLoop(run, trainer.segments(), done, 1, cfg.run.progress, "ppo", prior_s, log)

    def on_row(row):
        _curve(run.path, run.rows())  # at every evaluation: a run stopped by a time limit keeps its curve

    def postfix(row):
        return {"steps": row["step"], "impulse": f"{row['episode_max_impulse']:.3f}",
                "head": f"{row['episode_head_peak_g']:.1f}G", "tumbles": f"{row['episode_tumbled']:.1%}"}

    if not run.resumed:  # row 0: the starting policy, and Unplanned on the same falls
        row = {"iteration": 0, "step": 0, "wall_s": 0.0} | trainer.baseline(ts, starts)
        run.append_metrics(row)
        export(run.path / EXPORT, env, jaxppo.export_params(ts))
        on_row(row)

    def step(ts, i):
        ts, metrics = trainer.segment(ts, i, starts, stop=loop.stop_requested)
        if metrics is None:
            return ts, None
        export(run.path / EXPORT, env, jaxppo.export_params(ts))
        return ts, {"step": int(ts.step), "wall_s": round(loop.train_s, 2)} | metrics

    ts = loop.run_steps(ts, step, on_row=on_row, postfix=postfix)
    return _summary(cfg, env, run, int(ts.step), loop.train_s)


def _run_brax(cfg: PPOConfig, env: FallEnv, run: RunDirectory, log) -> dict:
    """Brax's ``ppo.train``, which owns its loop: its evaluations become the rows and its parameters the checkpoint
    (``run``'s files, as the jax trainer's); a resume continues for the steps that are left."""
    start_step, restore, t0, counter, prior_s = 0, None, time.perf_counter(), -1, 0.0
    if run.resumed:
        restore, counter, extra = run.load(_template(env, cfg))
        start_step, prior_s = int(extra["step"]), float(extra["train_s"])
    run.truncate_metrics(counter)
    rows = run.rows()
    state = {"step": start_step, "params": restore}

    def progress(step, metrics):
        row = {"iteration": len(rows), "step": start_step + int(step),
               "wall_s": round(prior_s + time.perf_counter() - t0, 2)}
        rows.append(row | {k.removeprefix("eval/"): float(v) for k, v in metrics.items() if k.startswith("eval/")})
        run.append_metrics(rows[-1])
        _curve(run.path, rows)

    def keep(step, params):
        state.update(step=int(step), params=params)
        run.save(params, len(rows) - 1, {"step": int(step), "train_s": prior_s + time.perf_counter() - t0})
        export(run.path / EXPORT, env, params, None)

    left = cfg.num_timesteps - start_step
    if left > 0:
        _, params, _ = ppo.train(env, dataclasses.replace(cfg, num_timesteps=left), progress,
                                 lambda step, make_policy, params: keep(start_step + int(step), params), restore)
        keep(cfg.num_timesteps, params)
    return _summary(cfg, env, run, state["step"], prior_s + time.perf_counter() - t0)


def _summary(cfg: PPOConfig, env: FallEnv, run: RunDirectory, env_steps: int, train_s: float) -> dict:
    rows = run.rows()
    last = rows[-1] if rows else {}
    summary = {"trainer": cfg.trainer, "env_steps": env_steps, "train_s": round(train_s, 1),
               "device": jax.devices()[0].device_kind, "eval_mean_max_impulse": last.get("episode_max_impulse"),
               "eval_head_peak_g": last.get("episode_head_peak_g"), "eval_tumble_rate": last.get("episode_tumbled"),
               "initial_eval_mean_max_impulse": rows[0].get("episode_max_impulse") if rows else None,
               "unplanned_eval_mean_max_impulse": rows[0].get("unplanned_episode_max_impulse") if rows else None,
               "control_hz": cfg.env.control_hz, "episode_steps": env.episode_steps,
               "observation_size": env.observation_size, "action_size": env.action_size}
    run.write_summary(summary)
    return summary


def _curve(run_dir: pathlib.Path, rows: list[dict]) -> None:
    if not rows:
        return
    from fallmace.infra.plots import ppo_curve

    ppo_curve(run_dir / "training_curve.png", rows)
