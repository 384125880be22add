"""Batched MJX steps of the BioloidGP on the CPU with XLA's intra-op pool as JAX starts it and at one thread
(``runtime.start_backends``): does the process wedge (docs/rl.md, "The CPU deadlock"), and how fast is each?

    python benchmarks/cpu_pool.py [--falls 256 32] [--calls 40] [--steps 20] [--timeout 240] [--out FILE.json]

Each (falls, pool) pair runs in its own process: ``--calls`` calls of one jitted ``lax.scan`` of ``--steps``
vmapped ``mjx.step``s from the first stance with random joint speeds (0.3 rad/s). A process that has not finished
within ``--timeout`` seconds, or that stops reporting calls for 60 s, is killed and reported as wedged, with the
calls it completed. Reported per pair: the first call's seconds (compile included) and the mean seconds of the
calls after the second (the second recompiles for the scan's own output layout).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

WORKER = r"""
import json, sys, time
from fallmace.infra.runtime import enable_compilation_cache, start_backends
falls, calls, steps, pool = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
enable_compilation_cache()
if pool == "one":
    start_backends()
import jax, jax.numpy as jnp
from mujoco import mjx
from fallmace.body.scene import make_scene
from fallmace.model.robot import load_robot
scene = make_scene(load_robot("bioloidgp"))
m = scene.mjx_model
d0 = mjx.make_data(m).replace(qpos=jnp.asarray(scene.stance_qpos[0]))
qvel = 0.3 * jax.random.normal(jax.random.PRNGKey(0), (falls, m.nv))
ds = jax.vmap(lambda v: d0.replace(qvel=v))(qvel)

@jax.jit
def run(ds):
    return jax.lax.scan(lambda d, _: (jax.vmap(mjx.step, (None, 0))(m, d), None), ds, None, length=steps)[0]

t0 = time.perf_counter()
for i in range(calls):
    ds = jax.block_until_ready(run(ds))
    print(json.dumps({"call": i, "s": time.perf_counter() - t0}), flush=True)
"""


def run_pair(falls: int, pool: str, calls: int, steps: int, timeout: float) -> dict:
    """One process of ``falls`` falls with the pool ``pool`` ("default" or "one"); its calls and whether it wedged."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-c", WORKER, str(falls), str(calls), str(steps), pool], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    os.set_blocking(proc.stdout.fileno(), False)
    times, start, last = [], time.monotonic(), time.monotonic()
    while proc.poll() is None and time.monotonic() - start < timeout and (not times or time.monotonic() - last < 60):
        for line in proc.stdout.readlines():
            if line.startswith("{"):
                times.append(json.loads(line)["s"])
                last = time.monotonic()
        time.sleep(0.2)
    for line in proc.stdout.readlines():
        if line.startswith("{"):
            times.append(json.loads(line)["s"])
    wedged = len(times) < calls
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    steady = [b - a for a, b in zip(times[1:], times[2:])]
    return {"falls": falls, "pool": pool, "calls_done": len(times), "wedged": wedged,
            "first_call_s": round(times[0], 1) if times else None,
            "s_per_call": round(sum(steady) / len(steady), 3) if steady else None,
            "steps_per_s": round(falls * steps * len(steady) / sum(steady)) if steady else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--falls", type=int, nargs="+", default=[256, 32])
    ap.add_argument("--calls", type=int, default=40)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--timeout", type=float, default=240)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    rows = []
    for falls in args.falls:
        for pool in ("default", "one"):
            rows.append(run_pair(falls, pool, args.calls, args.steps, args.timeout))
            print(json.dumps(rows[-1]), flush=True)
    result = {"cpu_count": os.cpu_count(), "affinity": sorted(os.sched_getaffinity(0)), "rows": rows}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
