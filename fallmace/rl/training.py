"""A PPO run of the fall environment: the run directory, the metrics log, checkpoints and the numpy export.

``run_ppo`` trains as ``PPOConfig`` says and writes, in the run directory:
config.json (the resolved config), metrics.jsonl (one row per evaluation),
checkpoint.msgpack (the latest parameters and their step, written atomically),
joint_policy.npz (the deterministic policy for ``fallmace.deploy.joint_policy``),
training_curve.png and summary.json. ``resume`` continues from the checkpoint
for the steps that are left.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
from flax import serialization

from fallmace.body.scene import make_scene
from fallmace.deploy.joint_policy import JOINT_POLICY_FORMAT, JointPolicy
from fallmace.infra.export_format import export_writer
from fallmace.infra.storage import atomic_write, atomic_write_text
from fallmace.learning.training import DeferredInterrupt
from fallmace.model.robot import load_robot
from fallmace.rl import jaxppo, ppo
from fallmace.rl.config import EnvConfig, PPOConfig
from fallmace.rl.env import FallEnv

CHECKPOINT = "checkpoint.msgpack"
EXPORT = "joint_policy.npz"
METRICS = "metrics.jsonl"


def make_env(cfg: PPOConfig) -> FallEnv:
    return FallEnv(make_scene(load_robot(cfg.robot)), cfg.env)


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


def save_checkpoint(run_dir: pathlib.Path, step: int, params, identity: dict) -> None:
    blob = serialization.to_bytes({"params": jax.device_get(params)})
    head = json.dumps({"step": int(step), "identity": identity}).encode()
    atomic_write(run_dir / CHECKPOINT, lambda f: f.write(len(head).to_bytes(8, "little") + head + blob))


def _read_checkpoint(path: pathlib.Path, template) -> tuple[dict, object]:
    """(head, params) of a checkpoint file: its JSON head (step, identity) and the params in ``template``'s tree."""
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8: 8 + n]), serialization.from_bytes({"params": template}, raw[8 + n:])["params"]


def load_checkpoint(run_dir: pathlib.Path, template, identity: dict):
    """(step, params) of the run's checkpoint; a corrupt one, or one of another config, is refused."""
    path = run_dir / CHECKPOINT
    try:
        head, params = _read_checkpoint(path, template)
    except Exception as e:  # noqa: BLE001 - any unreadable file is refused alike
        raise ValueError(f"checkpoint {path} is unreadable or corrupt ({type(e).__name__}: {e})") from e
    if head["identity"] != identity:
        raise ValueError(f"checkpoint {path} was written by another configuration; not resumed")
    return head["step"], params


def identity(cfg: PPOConfig) -> dict:
    """The fields a checkpoint must share to be resumed (not paths, names or progress)."""
    d = cfg.to_json()
    for k in ("out_dir", "run_name", "cache_dir", "progress", "init_from"):
        d.pop(k, None)
    for fields, where in ((LATER_ENV_FIELDS, d["env"]), (LATER_FIELDS, d)):  # added later: left out at their defaults
        for k, default in fields.items():                                     # (older runs resume)
            if where.get(k) == default:
                where.pop(k)
    return d


LATER_ENV_FIELDS = {k: getattr(EnvConfig(), k) for k in ("head_contact_weight", "filter_tau", "pitch_limit", "pitch_weight")}
"""EnvConfig fields added after runs were made, with their defaults (the identity of a run that leaves them there
is the identity it had before)."""
LATER_FIELDS = {"value_warmup_steps": PPOConfig().value_warmup_steps}
"""PPOConfig fields added after runs were made, with their defaults (as ``LATER_ENV_FIELDS``)."""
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
            head, saved = _read_checkpoint(src / CHECKPOINT, fresh)
        except Exception as e:  # noqa: BLE001 - any unreadable or mismatched file is refused alike
            raise ValueError(f"init_from {src}: {CHECKPOINT} is missing, corrupt or of other network sizes "
                             f"({type(e).__name__}: {e})") from e
        if head["identity"].get("trainer", "jax") != "jax":
            raise ValueError(f"init_from {src}: a checkpoint of the {head['identity']['trainer']} trainer; needs jax")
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


def run_ppo(cfg: PPOConfig, run_dir: pathlib.Path, resume: bool = False, log=print, trainer=None) -> dict:
    """Train (or continue) the run in ``run_dir``; returns the summary (also written to summary.json). ``trainer``:
    a ``jaxppo.Trainer`` of ``cfg`` to reuse (its compiled functions; the jax trainer only)."""
    env = make_env(cfg) if trainer is None else trainer.env
    ident = identity(cfg)
    start_step, restore, train_s = 0, None, 0.0
    rows: list[dict] = []
    if resume:
        start_step, restore = load_checkpoint(run_dir, _template(env, cfg), ident)
        if (run_dir / METRICS).is_file():
            rows = [json.loads(line) for line in (run_dir / METRICS).read_text().splitlines() if line.strip()]
            rows = [r for r in rows if r["step"] <= start_step]
        # The training time so far: the last kept evaluation's (a run that was stopped wrote no summary.json).
        train_s = rows[-1]["wall_s"] if rows else 0.0
    elif cfg.init_from:
        restore = initial_state(env, cfg)
    t0 = time.perf_counter()
    state = {"step": start_step}

    def record(step, metrics):
        row = {"step": int(step), "wall_s": round(train_s + time.perf_counter() - t0, 2)}
        row |= {k: float(v) for k, v in metrics.items()}
        rows.append(row)
        atomic_write(run_dir / METRICS, lambda f: f.write("".join(json.dumps(r) + "\n" for r in rows).encode()))
        _curve(run_dir, rows)  # at every evaluation: a run stopped by a time limit keeps its curve
        if cfg.progress:
            log(f"step {row['step']:>10}  mean max impulse {row.get('episode_max_impulse', float('nan')):.3f} N s  "
                f"head {row.get('episode_head_peak_g', float('nan')):.1f} G  "
                f"tumbles {row.get('episode_tumbled', float('nan')):.1%}  ({row['wall_s']:.0f} s)", flush=True)

    def keep(step, tree, params):
        state["step"] = int(step)
        save_checkpoint(run_dir, step, tree, ident)
        export(run_dir / EXPORT, env, params, None if cfg.trainer == "brax" else jaxppo.OBS_CLIP)

    if cfg.trainer == "brax":
        left = cfg.num_timesteps - start_step
        if left > 0:
            def progress(step, metrics):
                record(start_step + step, {k.removeprefix("eval/"): v for k, v in metrics.items()
                                           if k.startswith("eval/")})

            def params_fn(step, make_policy, params):
                keep(start_step + int(step), params, params)

            _, params, _ = ppo.train(env, dataclasses.replace(cfg, num_timesteps=left), progress, params_fn, restore)
            keep(cfg.num_timesteps, params, params)
    else:
        def on_eval(step, metrics, ts):
            record(step, metrics)
            keep(step, ts, jaxppo.export_params(ts))

        interrupt = DeferredInterrupt()  # a first Ctrl-C (or `timeout -s INT`) ends the update, evaluates, checkpoints
        try:
            ts = jaxppo.train(env, cfg, on_eval, restore, trainer, stop=lambda: interrupt.requested)
        finally:
            interrupt.restore()
        if int(ts.step) != state["step"]:
            keep(int(ts.step), ts, jaxppo.export_params(ts))
        if interrupt.requested:
            log(f"interrupted: checkpoint at step {int(ts.step)} in {run_dir / CHECKPOINT}; continue with --resume",
                flush=True)
            raise KeyboardInterrupt
    train_s += time.perf_counter() - t0
    last = rows[-1] if rows else {}
    summary = {"trainer": cfg.trainer, "env_steps": int(state["step"]), "train_s": round(train_s, 1),
               "device": jax.devices()[0].device_kind, "eval_mean_max_impulse": last.get("episode_max_impulse"),
               "eval_head_peak_g": last.get("episode_head_peak_g"), "eval_tumble_rate": last.get("episode_tumbled"),
               "initial_eval_mean_max_impulse": rows[0].get("episode_max_impulse") if rows else None,
               "unplanned_eval_mean_max_impulse": rows[0].get("unplanned_episode_max_impulse") if rows else None,
               "control_hz": cfg.env.control_hz, "episode_steps": env.episode_steps,
               "observation_size": env.observation_size, "action_size": env.action_size}
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def _curve(run_dir: pathlib.Path, rows: list[dict]) -> None:
    if not rows:
        return
    from fallmace.infra.plots import ppo_curve

    ppo_curve(run_dir / "training_curve.png", rows)
