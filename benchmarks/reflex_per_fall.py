"""How soft can one fall be? The cross-entropy method over a two-keyframe joint-space schedule, per fall, in CPU MuJoCo.

    python benchmarks/reflex_per_fall.py [--cases two_feet:3 unbalanced:5 one_foot:6] [--iterations 12]
                                         [--population 48] [--workers 2] [--out FILE.json]

For each case (stance:push N, pushed for 0.1 s at the push site) the search
optimises 18 numbers: two keyframes of offsets on the eight sagittal joint
groups (mirrored as ``ik.Kinematics`` mirrors them) and their start times after
the push's end, each candidate a whole 1.5 s fall in CPU MuJoCo (float64). The
cost is the fall's max 20 ms impulse (from ``mj_contactForce``, the metric of
``body.contacts``) plus 1 N s if the torso passes upside down. It then replays
the best schedule of each case at every push 1-8 N of the same stance: how far a
schedule found for one fall carries. This is the bound behind ``docs/reflex.md``:
it says what the robot's servos can do, not what a controller learned on
randomised falls does (``fallmace reflex`` is that).
"""

from __future__ import annotations

import argparse
import json
import time
from multiprocessing import get_context

import mujoco
import numpy as np

from fallmace.body import contacts
from fallmace.body.reference import push_cpu
from fallmace.body.rollout import GRAVITY
from fallmace.body.scene import make_scene
from fallmace.model.robot import load_robot

_SCENE = None


def _scene():
    global _SCENE  # one scene per worker process, built on first use (the pool's initialiser would pickle it)
    if _SCENE is None:
        _SCENE = make_scene(load_robot("bioloidgp"))
    return _SCENE


def basis(scene) -> np.ndarray:
    """(G, nu) each sagittal group's signed share of every actuator."""
    m = scene.mj_model
    joint_of = [m.joint(m.actuator_trnid[a, 0]).name for a in range(m.nu)]
    out = np.zeros((len(scene.spec.sampler.joint_groups), m.nu))
    for g, (group, signs) in enumerate(zip(scene.spec.sampler.joint_groups, scene.spec.sampler.joint_signs)):
        for j, s in zip(group, signs):
            out[g, joint_of.index(j)] = s
    return out


def fall(stance: int, push: float, params: np.ndarray, push_s: float = 0.1, duration_s: float = 1.5) -> dict:
    """One fall under the schedule ``params`` (18,): max impulse (N s), head peak (G), tumbled, max torso pitch (deg)."""
    scene = _scene()
    m, d = scene.mj_model, mujoco.MjData(scene.mj_model)
    b = basis(scene)
    g = b.shape[0]
    d.qpos[:] = scene.stance_qpos[stance]
    base = scene.stance_ctrl[stance].copy()
    d.ctrl[:] = base
    mujoco.mj_forward(m, d)
    lo, hi = m.actuator_ctrlrange.T
    key = [np.clip(base + params[k * g:(k + 1) * g] @ b, lo, hi) for k in range(2)]
    t0 = push_s + max(0.0, params[2 * g])
    t1 = t0 + max(0.0, params[2 * g + 1])
    n = int(round(duration_s / scene.dt))
    total, f = np.zeros(n), np.zeros(6)
    pitch, max_pitch, head = None, -np.inf, 0.0
    for k in range(n):
        push_cpu(scene, d, push if d.time < push_s else 0.0)
        if d.time >= t1:
            d.ctrl[:] = key[1]
        elif d.time >= t0:
            d.ctrl[:] = key[0]
        mujoco.mj_step(m, d)
        for i in range(d.ncon):
            if d.contact[i].efc_address >= 0:
                mujoco.mj_contactForce(m, d, i, f)
                total[k] += f[0] * abs(d.contact[i].frame[2])
        up = d.xmat[scene.torso_body].reshape(3, 3)[:, 2]
        raw = np.arctan2(up @ scene.forward, up @ scene.up)
        pitch = raw if pitch is None else pitch + (raw - pitch + np.pi) % (2 * np.pi) - np.pi
        max_pitch = max(max_pitch, pitch)
        head = max(head, np.linalg.norm(d.sensordata[scene.imu_adr:scene.imu_adr + 3]) / GRAVITY)
    j = contacts.step_impulses(total, scene.mass, GRAVITY, scene.dt)
    return {"max_impulse": float(contacts.window_sums(j, scene.dt).max()), "head_peak_g": float(head),
            "tumbled": bool(max_pitch > np.pi), "max_pitch_deg": float(np.degrees(max_pitch))}


def _one(args):
    return fall(*args)


def cost(r: dict) -> float:
    return r["max_impulse"] + (1.0 if r["tumbled"] else 0.0)


def search(pool, stance: int, push: float, iterations: int, population: int, elites: int, seed: int):
    """The cross-entropy method on one fall: (best params, its fall, the per-iteration best cost)."""
    g = basis(_scene()).shape[0]
    rng = np.random.default_rng(seed)
    mean = np.concatenate([np.zeros(2 * g), [0.0, 0.1]])
    std = np.concatenate([np.full(2 * g, 0.6), [0.05, 0.1]])
    best, best_cost, curve = mean, np.inf, []
    for _ in range(iterations):
        cand = mean + std * rng.standard_normal((population, mean.size))
        cand[0] = mean
        costs = np.array([cost(r) for r in pool.map(_one, [(stance, push, c) for c in cand])])
        order = np.argsort(costs)[:elites]
        if costs[order[0]] < best_cost:
            best, best_cost = cand[order[0]].copy(), float(costs[order[0]])
        mean, std = cand[order].mean(0), 0.7 * std + 0.3 * cand[order].std(0) + 1e-3
        curve.append(best_cost)
    return best, fall(stance, push, best), curve


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", nargs="+", default=["two_feet:3", "unbalanced:5", "one_foot:6"])
    p.add_argument("--iterations", type=int, default=12)
    p.add_argument("--population", type=int, default=48)
    p.add_argument("--elites", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="")
    a = p.parse_args()
    spec = load_robot("bioloidgp")
    out = []
    with get_context("spawn").Pool(a.workers) as pool:
        for case in a.cases:
            name, push = case.split(":")
            stance, push = spec.stance_index(name), float(push)
            t = time.time()
            zero = np.zeros(2 * basis(_scene()).shape[0] + 2)
            zero[-2:] = 10.0  # keyframes after the fall's end: Unplanned
            unplanned = fall(stance, push, zero)
            params, best, curve = search(pool, stance, push, a.iterations, a.population, a.elites, a.seed)
            carry = [{"push_N": f, "unplanned": fall(stance, float(f), zero)["max_impulse"],
                      "schedule": fall(stance, float(f), params)} for f in range(1, 9)]
            row = {"stance": name, "push_N": push, "unplanned": unplanned, "best": best, "curve": curve,
                   "params": params.tolist(), "carried_to_pushes": carry, "search_s": round(time.time() - t, 1)}
            out.append(row)
            mu = np.mean([c["unplanned"] for c in carry])
            ms = np.mean([c["schedule"]["max_impulse"] for c in carry])
            print(f"{name} {push:.0f} N: Unplanned {unplanned['max_impulse']:.3f} N s ({unplanned['head_peak_g']:.1f} G), "
                  f"best schedule {best['max_impulse']:.3f} N s ({best['head_peak_g']:.1f} G, tumbled {best['tumbled']}); "
                  f"at pushes 1-8 N: Unplanned {mu:.3f}, this schedule {ms:.3f} "
                  f"({sum(c['schedule']['tumbled'] for c in carry)} tumbles); {row['search_s']:.0f} s", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
