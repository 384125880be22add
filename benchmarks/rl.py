"""The fall environment's throughput (control steps per second of ``FallEnv.step``, batched, random actions) and
PPO's training throughput (``jaxppo.Trainer``: control steps per second of whole updates, rollout and SGD).

    python benchmarks/rl.py [--batches 64] [--steps 10] [--preset quick|cpu|gpu] [--ppo-updates 3] [--impls jax warp]
        [--out FILE.json]

For each batch size: ``reset`` (timed apart, compile included: it runs the push
phase) and ``--steps`` control steps in one jitted ``lax.scan`` under random
actions in [-1, 1], timed after its compile (the best of two). Each control
step is ``substeps`` physics steps (40 at the quick preset's 25 Hz, 20 at the
default 50 Hz); physics steps per second are reported beside. With ``--ppo-updates N``, for each
batch size the preset's PPO at ``num_envs`` = batch (``batch_size`` = batch,
``num_minibatches`` 4: four segments of ``unroll_length`` per fall and update)
runs one update (compile) and then N, timed. ``--impls``: each row on each of MJX's
backends (``PhysicsConfig.impl``), the preset's environment otherwise unchanged.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

from fallmace.infra.runtime import prepare_mjx_process
from fallmace.rl.config import PPO_PRESETS
from fallmace.rl.training import make_env


def ppo_throughput(env, cfg, n_updates: int) -> dict:
    """Wall time of ``n_updates`` PPO updates (after a first, compiling one) of ``cfg`` on ``env``."""
    from fallmace.rl import jaxppo

    tr = jaxppo.Trainer(env, cfg)
    ts = jaxppo.init_state(env, cfg, jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    ts, _ = tr.run_updates(ts, 1)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    ts, _ = tr.run_updates(ts, n_updates)
    jax.block_until_ready(ts.step)
    per = (time.perf_counter() - t0) / n_updates
    return {"ppo_steps_per_update": tr.steps_per_update, "ppo_update_s": per, "ppo_first_update_s": first,
            "ppo_env_steps_per_s": tr.steps_per_update / per}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[64])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--preset", choices=list(PPO_PRESETS), default="quick")
    ap.add_argument("--ppo-updates", type=int, default=0, help="timed PPO updates per batch size (0: none)")
    ap.add_argument("--impls", nargs="+", default=["jax"], choices=["jax", "warp"], help="MJX's backends to time")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    prepare_mjx_process()  # before any JAX computation (docs/rl.md, "The CPU deadlock")
    rows = []
    preset, largest = PPO_PRESETS[args.preset][1], max(args.batches)

    def on(impl: str):
        """The preset on MJX's backend ``impl``, its Warp buffers sized for the largest batch."""
        env = dataclasses.replace(preset.env, physics=dataclasses.replace(preset.env.physics, impl=impl,
                                                                          max_worlds=largest))
        return dataclasses.replace(preset, env=env, num_envs=largest, num_eval_envs=min(preset.num_eval_envs, largest))

    envs = {impl: make_env(on(impl)) for impl in args.impls}  # one environment (one scene) per backend
    for impl, b in [(impl, b) for impl in args.impls for b in args.batches]:
        env = envs[impl]
        reset = jax.jit(jax.vmap(env.reset))

        @jax.jit
        def run(state, key):
            def body(st, k):
                act = jax.random.uniform(k, (b, env.action_size), minval=-1.0, maxval=1.0)
                return jax.vmap(env.step)(st, act), None

            return jax.lax.scan(body, state, jax.random.split(key, args.steps))[0]

        t0 = time.perf_counter()
        state = jax.block_until_ready(reset(jax.random.split(jax.random.PRNGKey(0), b)))
        reset_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
        first = time.perf_counter() - t0
        walls = []
        for i in range(2):
            t0 = time.perf_counter()
            jax.block_until_ready(run(state, jax.random.PRNGKey(2 + i)))
            walls.append(time.perf_counter() - t0)
        wall = min(walls)
        sps = b * args.steps / wall
        row = {"impl": impl, "batch": b, "control_steps": args.steps, "substeps": env.substeps, "wall_s": wall,
               "env_steps_per_s": sps, "physics_steps_per_s": sps * env.substeps, "reset_s_with_compile": reset_s,
               "first_call_s": first}
        print(f"{impl:5s} batch {b:6d}: {sps:10.0f} env steps/s ({sps * env.substeps:12.0f} physics steps/s); "
              f"reset {reset_s:.1f} s, first call {first:.1f} s (compile)", flush=True)
        if args.ppo_updates:
            row |= ppo_throughput(env, dataclasses.replace(on(impl), num_envs=b, batch_size=b, num_minibatches=4),
                                  args.ppo_updates)
            print(f"{impl:5s} batch {b:6d}: PPO {row['ppo_env_steps_per_s']:10.0f} env steps/s of training "
                  f"({row['ppo_update_s']:.2f} s per update of {row['ppo_steps_per_update']} steps; first "
                  f"{row['ppo_first_update_s']:.1f} s)", flush=True)
        rows.append(row)
        if args.out:
            with open(args.out, "w") as f:
                json.dump({"device": jax.devices()[0].device_kind, "preset": args.preset, "rows": rows,
                           "control_hz": env.config.control_hz}, f, indent=2)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "preset": args.preset, "rows": rows,
                       "control_hz": env.config.control_hz}, f, indent=2)


if __name__ == "__main__":
    main()
