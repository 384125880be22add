"""The fall environment's throughput: control steps per second of ``FallEnv.step``, batched, random actions.

    python benchmarks/rl.py [--batches 64] [--steps 10] [--preset quick|gpu] [--out FILE.json]

For each batch size: ``reset`` (timed apart, compile included: it runs the push
phase) and ``--steps`` control steps in one jitted ``lax.scan`` under random
actions in [-1, 1], timed after its compile (the best of two). Each control
step is ``substeps`` physics steps (40 at the quick preset's 25 Hz, 20 at the
default 50 Hz); physics steps per second are reported beside.
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from fallmace.infra.runtime import enable_compilation_cache
from fallmace.rl.config import PPO_PRESETS
from fallmace.rl.training import make_env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[64])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--preset", choices=list(PPO_PRESETS), default="quick")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    enable_compilation_cache()
    env = make_env(PPO_PRESETS[args.preset][1])
    rows = []
    for b in args.batches:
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
        row = {"batch": b, "control_steps": args.steps, "substeps": env.substeps, "wall_s": wall, "env_steps_per_s": sps,
               "physics_steps_per_s": sps * env.substeps, "reset_s_with_compile": reset_s, "first_call_s": first}
        rows.append(row)
        print(f"batch {b:6d}: {sps:10.0f} env steps/s ({sps * env.substeps:12.0f} physics steps/s); "
              f"reset {reset_s:.1f} s, first call {first:.1f} s (compile)", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": jax.devices()[0].device_kind, "preset": args.preset, "rows": rows,
                       "control_hz": env.config.control_hz}, f, indent=2)


if __name__ == "__main__":
    main()
