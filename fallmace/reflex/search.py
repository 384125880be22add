"""Learning a fall reflex in MJX: the cross-entropy method over each stance's keyframe schedule (``reflex.controller``).

Per stance, a Gaussian over the schedule's parameters (K keyframes x G group
offsets, and K delays) is sampled into ``population`` candidates; each runs the
same ``falls`` randomised pushed falls of that stance (fresh ones every
iteration: common random numbers within it, no over-fitting to one set), all
stances and candidates in one batched MJX rollout. A candidate's cost is the
mean over its falls of its max impulse plus the ``cost`` terms (``config.FallCostConfig``: tumbles, head
peak, head contact, pitch); the ``elites`` cheapest move the Gaussian (mean and standard
deviation refitted, the deviation smoothed and floored). The Gaussian's mean
runs a fixed set of validation falls every ``eval_every`` iterations; the
schedule with the lowest validation cost is the one kept.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.body import falls, ik
from fallmace.body.scene import Scene
from fallmace.config import RandomFallsConfig
from fallmace.deploy.reflex import TRIGGERS
from fallmace.reflex import controller as reflex
from fallmace.reflex.config import ReflexConfig


@struct.dataclass
class Gaussian:
    """The search distribution of every stance (numpy)."""

    mean: np.ndarray
    """(S, D) the parameters' means: K x G offsets (rad), then K delays (s, or rad with the pitch trigger)."""
    std: np.ndarray
    """(S, D) their standard deviations."""


def initial(cfg: ReflexConfig, n_stances: int, n_groups: int, scene: Scene | None = None) -> Gaussian:
    """The first Gaussian: no offsets and the configured delays (or ``cfg.init_from``'s schedule, read for
    ``scene``); the configured deviations."""
    k, triggers = cfg.keyframes, cfg.stance_triggers(n_stances)
    repeat = lambda v: [v[min(i, len(v) - 1)] for i in range(k)]  # noqa: E731
    mean = np.stack([np.concatenate([np.zeros(k * n_groups), repeat(cfg.init_pitch if t == "pitch" else cfg.init_delays)])
                     for t in triggers])
    if cfg.init_from and scene is not None:
        start, _ = reflex.load(cfg.init_from, scene)
        if start.trigger_codes(n_stances).tolist() != [TRIGGERS.index(t) for t in triggers]:
            raise ValueError(f"ReflexConfig.init_from: {cfg.init_from}'s stances are triggered by "
                             f"{list(start.triggers)}, not {list(triggers)}")
        shape = np.shape(start.poses)
        if shape[0] != n_stances or shape[2] != n_groups or not 1 <= shape[1] <= k:
            raise ValueError(f"ReflexConfig.init_from: {cfg.init_from} holds {shape} keyframe offsets, not "
                             f"{(n_stances, k, n_groups)} (or fewer keyframes)")
        # A reflex of fewer keyframes goes on as this one: its last keyframe repeated, the added ones starting at the
        # configured delays after it, so the schedule starts as the earlier reflex and the search may move the rest.
        extra = k - shape[1]
        poses = np.concatenate([np.asarray(start.poses)] + [np.asarray(start.poses)[:, -1:]] * extra, 1)
        delays = np.concatenate([np.asarray(start.delays), mean[:, k * n_groups + shape[1]:]], 1)
        mean = np.concatenate([poses.reshape(n_stances, -1), delays], 1)
    std = np.stack([np.concatenate([np.full(k * n_groups, cfg.init_pose_std),
                                    np.full(k, cfg.init_pitch_std if t == "pitch" else cfg.init_delay_std)])
                    for t in triggers])
    return Gaussian(mean=mean, std=std)


def unpack(x, keyframes: int, n_groups: int, triggers: tuple[str, ...] = ("time",)) -> reflex.Reflex:
    """(..., D) parameters -> the reflex they stand for, (..., K, G) poses and (..., K) delays (clipped at 0)."""
    x = jnp.asarray(x)
    poses = x[..., : keyframes * n_groups].reshape(*x.shape[:-1], keyframes, n_groups)
    return reflex.Reflex(poses=poses, delays=jnp.maximum(x[..., keyframes * n_groups:], 0.0), triggers=tuple(triggers))


def stance_starts(scene: Scene, key, n: int, cfg: RandomFallsConfig) -> falls.Starts:
    """(S x n,) randomised starts, ``n`` of each stance in stance order."""
    keys = jax.random.split(key, len(scene.spec.stances))
    parts = [falls.random_starts(scene, keys[s], n, cfg, s) for s in range(len(scene.spec.stances))]
    return jax.tree.map(lambda *x: jnp.concatenate(x), *parts)


def head_part(scene: Scene) -> int:
    """The index of robot.toml's "head" part in a summary's ``part_window_impulse``."""
    return scene.spec.part_index("head")


def cost(summary: falls.FallSummary, cfg: ReflexConfig, head: int) -> np.ndarray:
    """(B,) per fall: max impulse + tumble penalty + head weight x head peak + head contact weight x the head part's
    largest window (part ``head`` of ``part_window_impulse``) + head touch penalty if the head part touched the floor
    + pitch weight x the torso's largest pitch past
    ``pitch_limit`` + tilt weight x its largest tilt past ``tilt_limit`` (N s)."""
    c = cfg.cost
    over_pitch = np.maximum(np.asarray(summary.max_torso_pitch) - c.pitch_limit, 0.0)
    over_tilt = np.maximum(np.asarray(summary.max_torso_tilt) - c.tilt_limit, 0.0)
    return (np.asarray(summary.max_window_impulse) + c.tumble_penalty * summary.tumbled
            + c.head_weight * np.asarray(summary.peak_accel_g)
            + c.head_contact_weight * np.asarray(summary.part_window_impulse)[:, head]
            + c.head_touch_penalty * np.isfinite(np.asarray(summary.first_touch)[:, head])
            + c.pitch_weight * over_pitch + c.tilt_weight * over_tilt)


def run_candidates(scene: Scene, kin: ik.Kinematics, sims, params, n_falls: int, cfg: ReflexConfig):
    """Every stance's candidates on its falls: ``sims`` (S x F,) pushed falls in stance order, ``params`` (S, P, D).
    Returns the summaries of the (S x P x F,) falls, candidate-major within each stance."""
    s, p, _ = params.shape
    idx = (np.arange(s)[:, None, None] * n_falls + np.arange(n_falls)[None, None, :]) + np.zeros((1, p, 1), int)
    tiled = jax.tree.map(lambda x: x[idx.reshape(-1)], sims)
    sched = unpack(np.repeat(params, n_falls, axis=1).reshape(s * p * n_falls, -1), cfg.keyframes, kin.lo.shape[0])
    codes = np.repeat(reflex.trigger_codes(cfg.stance_triggers(s), s), p * n_falls)
    cs = jax.vmap(lambda q, c, po, de, g: reflex.reflex_state(kin, q, c, po, de, g))(tiled.qpos0, tiled.ctrl0,
                                                                                      sched.poses, sched.delays, codes)
    return _rollout(scene, tiled, cs, cfg)


def _rollout(scene: Scene, sims, cs, cfg: ReflexConfig) -> falls.FallSummary:
    """The reflex falls of ``sims`` (B,) with controller states ``cs``, in chunks of ``cfg.chunk`` falls."""
    b = jax.tree.leaves(sims)[0].shape[0]
    size = cfg.chunk if 0 < cfg.chunk < b else b
    pieces = []
    for lo in range(0, b, size):
        idx = np.minimum(np.arange(lo, lo + size), b - 1)  # the last chunk padded with its last fall
        pick = lambda tree: jax.tree.map(lambda x: x[idx], tree)  # noqa: E731
        summary, _ = falls.continue_falls(scene, reflex.reflex_control, pick(sims), pick(cs), duration_s=cfg.duration_s,
                                          inputs=reflex.ReflexInputs())
        pieces.append(jax.tree.map(lambda x: np.asarray(x)[: min(size, b - lo)], summary))
    return jax.tree.map(lambda *x: np.concatenate(x), *pieces)


def refit(g: Gaussian, params: np.ndarray, costs: np.ndarray, cfg: ReflexConfig, floor: np.ndarray) -> Gaussian:
    """The next Gaussian from the (S, P, D) candidates and their (S, P) costs: the elites' mean, the deviation
    smoothed with the previous one and floored at ``floor`` (S, D)."""
    order = np.argsort(costs, axis=1)[:, : cfg.elites]
    elite = np.take_along_axis(params, order[:, :, None], axis=1)
    std = cfg.smoothing * g.std + (1 - cfg.smoothing) * elite.std(1)
    return Gaussian(mean=elite.mean(1), std=np.maximum(std, floor))


def sample(g: Gaussian, key, population: int) -> np.ndarray:
    """(S, P, D) candidates; candidate 0 of each stance is the mean itself."""
    noise = np.array(jax.random.normal(key, (g.mean.shape[0], population, g.mean.shape[1])))
    noise[:, 0] = 0.0
    return g.mean[:, None] + g.std[:, None] * noise


@struct.dataclass
class SearchState:
    """Where a search stands (numpy leaves; a pytree, which a checkpoint holds)."""

    iteration: int
    """Iterations done."""
    gaussian: Gaussian
    best: np.ndarray
    """(S, D) each stance's schedule with the lowest validation cost so far."""
    best_cost: np.ndarray
    """(S,) its validation cost (inf before the first validation)."""


def start_state(cfg: ReflexConfig, n_stances: int, n_groups: int, scene: Scene | None = None) -> SearchState:
    g = initial(cfg, n_stances, n_groups, scene)
    return SearchState(iteration=0, gaussian=g, best=g.mean.copy(), best_cost=np.full(n_stances, np.inf))


def stance_figures(summary: falls.FallSummary, cfg: ReflexConfig, n_stances: int, head: int) -> dict:
    """Per stance (lists of S): mean cost, mean max impulse (N s), mean head peak (G), tumbles, mean largest window
    of the head part (N s) and the falls whose head part touched, of (S x n,) falls."""
    shape = (n_stances, -1)
    head_window = np.asarray(summary.part_window_impulse)[:, head].reshape(shape)
    return {"cost": cost(summary, cfg, head).reshape(shape).mean(1).tolist(),
            "max_impulse": np.asarray(summary.max_window_impulse).reshape(shape).mean(1).tolist(),
            "head_peak_g": np.asarray(summary.peak_accel_g).reshape(shape).mean(1).tolist(),
            "tumbles": summary.tumbled.reshape(shape).sum(1).astype(int).tolist(),
            "head_contact": head_window.mean(1).tolist(),
            "head_touched": (np.isfinite(np.asarray(summary.first_touch)[:, head]).reshape(shape)).sum(1).tolist()}


def validation_falls(scene: Scene, cfg: ReflexConfig):
    """The fixed validation falls (S x eval_falls,), pushed: drawn with ``seed`` + 1."""
    start = stance_starts(scene, jax.random.PRNGKey(cfg.seed + 1), cfg.eval_falls, cfg.random)
    return falls.push_starts(scene, start, cfg.random.push_s_max)[0]


def search_step(scene: Scene, kin: ik.Kinematics, cfg: ReflexConfig, state: SearchState, val) -> tuple[SearchState, dict]:
    """One iteration of the cross-entropy method from ``state`` on the pushed validation falls ``val``
    (``validation_falls``): sample, run, refit, and every ``eval_every`` iterations validate the new mean. Returns the
    state after it and the iteration's figures (a dict of lists, one entry per stance)."""
    n_st, n_gr = len(scene.spec.stances), kin.lo.shape[0]
    floor = cfg.min_std * initial(cfg, n_st, n_gr).std
    it = int(state.iteration)
    k_falls, k_sample = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), it))
    sims = val if cfg.fixed_falls else \
        falls.push_starts(scene, stance_starts(scene, k_falls, cfg.falls, cfg.random), cfg.random.push_s_max)[0]
    params = sample(state.gaussian, k_sample, cfg.population)
    summary = run_candidates(scene, kin, sims, params, cfg.falls, cfg)
    costs = cost(summary, cfg, head_part(scene)).reshape(n_st, cfg.population, cfg.falls).mean(-1)
    g = refit(state.gaussian, params, costs, cfg, floor)
    metrics = {"train_cost_mean": costs[:, 0].tolist(), "train_cost_best": costs.min(1).tolist(),
               "std_pose": g.std[:, : cfg.keyframes * n_gr].mean(1).tolist()}
    best, best_cost = state.best, state.best_cost
    if (it + 1) % cfg.eval_every == 0 or it + 1 == cfg.iterations:
        fig = stance_figures(run_candidates(scene, kin, val, g.mean[:, None], cfg.eval_falls, cfg), cfg, n_st,
                             head_part(scene))
        better = np.asarray(fig["cost"]) < best_cost
        best = np.where(better[:, None], g.mean, best)
        best_cost = np.where(better, fig["cost"], best_cost)
        metrics |= {f"val_{k}": v for k, v in fig.items()} | {"val_best_cost": best_cost.tolist()}
    return SearchState(iteration=it + 1, gaussian=g, best=best, best_cost=best_cost), metrics


def search(scene: Scene, kin: ik.Kinematics, cfg: ReflexConfig, state: SearchState | None = None, val=None) -> SearchState:
    """The cross-entropy method to ``cfg.iterations`` (from ``state``, a resumed search, if given), with no files:
    ``search_step`` repeated (``reflex.training.run_reflex`` drives the same step through the run lifecycle).
    ``val``: the pushed validation falls, if the caller has them already (``validation_falls``)."""
    n_st, n_gr = len(scene.spec.stances), kin.lo.shape[0]
    state = start_state(cfg, n_st, n_gr, scene) if state is None else state
    val = validation_falls(scene, cfg) if val is None else val
    while int(state.iteration) < cfg.iterations:
        state, _ = search_step(scene, kin, cfg, state, val)
    return state


def unplanned_validation(scene: Scene, cfg: ReflexConfig, val=None) -> dict:
    """The validation falls' figures under Unplanned (the baseline), per stance."""
    val = validation_falls(scene, cfg) if val is None else val
    summary, _ = falls.unplanned_falls(scene, val, duration_s=cfg.duration_s)
    return stance_figures(summary, cfg, len(scene.spec.stances), head_part(scene))
