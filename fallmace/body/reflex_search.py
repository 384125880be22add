"""Learning a fall reflex in MJX: the cross-entropy method over each stance's keyframe schedule (``body.reflex``).

Per stance, a Gaussian over the schedule's parameters (K keyframes x G group
offsets, and K delays) is sampled into ``population`` candidates; each runs the
same ``falls`` randomised pushed falls of that stance (fresh ones every
iteration: common random numbers within it, no over-fitting to one set), all
stances and candidates in one batched MJX rollout. A candidate's cost is the
mean over its falls of ``max impulse + tumble_penalty x tumbled + head_weight
x head peak``; the ``elites`` cheapest move the Gaussian (mean and standard
deviation refitted, the deviation smoothed and floored). The Gaussian's mean
runs a fixed set of validation falls every ``eval_every`` iterations; the
schedule with the lowest validation cost is the one kept.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.body import falls, ik, reflex
from fallmace.body.scene import Scene
from fallmace.config import RandomFallsConfig, _check
from fallmace.deploy.reflex import TRIGGERS, stance_triggers


@dataclasses.dataclass(frozen=True)
class ReflexConfig:
    """train_reflex.py: a fall reflex per stance learned by the cross-entropy method on batched MJX falls."""

    robot: str = "bioloidgp"
    """Robot: a folder name under fallmace/robots/ or a path to a robot folder."""
    keyframes: int = 2
    """Keyframes of each stance's schedule."""
    trigger: str = "time"
    """What starts each keyframe (``deploy.reflex.TRIGGERS``): "time", delays (s) from the detected onset (open loop);
    "pitch", the torso's pitch (rad) reaching thresholds (the reflex reads how far the fall has gone); or "push",
    times (s) from the push's start, not before the onset (``init_delays`` then count from the push). One name for
    every stance, or one per stance in the robot's stance order, comma-separated (e.g. "pitch,push,push")."""
    iterations: int = 20
    """Cross-entropy iterations."""
    population: int = 64
    """Candidate schedules per stance and iteration."""
    elites: int = 8
    """The cheapest candidates that refit the Gaussian."""
    falls: int = 32
    """Randomised falls per stance and iteration, each run by every candidate."""
    eval_falls: int = 32
    """Validation falls per stance (drawn with ``seed`` + 1, fixed); the schedule kept is the one with the lowest
    validation cost."""
    eval_every: int = 1
    """Iterations between validations of the Gaussian's mean."""
    fixed_falls: bool = False
    """Search on the validation falls themselves (``falls`` must equal ``eval_falls``) instead of fresh randomised
    falls each iteration: fits a reflex to given scenarios (and the tiny CPU test)."""
    init_pose_std: float = 0.6
    """Initial standard deviation of the group offsets (rad)."""
    init_delay_std: float = 0.05
    """Initial standard deviation of the delays (s)."""
    init_delays: tuple[float, ...] = (0.0, 0.1)
    """Initial mean delays (s), one per keyframe (the last value repeats if there are more keyframes); trigger
    "time"."""
    init_pitch: tuple[float, ...] = (0.2, 0.3)
    """Initial mean pitch increments (rad), one per keyframe (the last value repeats); trigger "pitch": keyframe k
    starts at their running sum (0.2 and 0.5 rad: from upright to lying face down is 1.57)."""
    init_pitch_std: float = 0.15
    """Initial standard deviation of the pitch increments (rad); trigger "pitch"."""
    init_from: str = ""
    """A reflex (a train_reflex.py run directory or its reflex.npz) whose schedule is the initial mean, instead of
    no offsets and ``init_delays``: a search that goes on from an earlier one with fresh deviations. It may have
    fewer keyframes: its last one is then repeated, the added ones starting at the configured delays after it."""
    min_std: float = 0.02
    """Floor of every standard deviation (as a fraction of its initial value)."""
    smoothing: float = 0.3
    """Weight of the previous standard deviation in each refit (0: the elites' alone)."""
    tumble_penalty: float = 1.0
    """Cost (N s) of a fall that goes over the head (``rollout.tumbled``)."""
    head_weight: float = 0.01
    """Cost (N s per G) of the head's peak acceleration."""
    head_contact_weight: float = 0.0
    """Cost (N s per N s) of the head part's floor contact: its largest 20 ms impulse (robot.toml's "head" part, the
    head and chest on the BioloidGP), added to the whole body's max impulse that already counts it once. A fall
    that ends on the head or the torso is a failed fall, however soft."""
    pitch_limit: float = 3.1416
    """Torso pitch (rad, from upright, forward positive) past which ``pitch_weight`` charges (pi: upside down)."""
    pitch_weight: float = 0.0
    """Cost (N s per rad) of the torso's largest pitch past ``pitch_limit``: a fall that lands with the hips high and
    the torso past 150 degrees (2.62 rad) is one small push from going over the head, which ``tumble_penalty``
    charges only once it has happened."""
    duration_s: float = 1.5
    """Length of each fall from the push's start (s), as eval.py --full-body's."""
    random: RandomFallsConfig = RandomFallsConfig()
    """The randomised falls (as eval.py --full-body --random-falls draws them)."""
    seed: int = 0
    """Seed of the falls and of the sampling."""
    out_dir: str = "runs"
    """Parent directory of the run directory."""
    run_name: str = ""
    """Run directory name (default: reflex-<timestamp>)."""
    chunk: int = 0
    """Falls per MJX call (0: every candidate's falls in one batch, as on a GPU). The last chunk is padded to the same
    size, so one compiled rollout serves them all. Smaller calls bound a CPU's memory; train_reflex.py starts JAX so that
    no call size deadlocks jaxlib's batched Cholesky (docs/rl.md, "The CPU deadlock")."""
    progress: bool = True
    """Print a line per iteration."""

    def __post_init__(self):
        n = type(self).__name__
        for field, lo in (("keyframes", 1), ("iterations", 1), ("population", 2), ("elites", 1), ("falls", 1),
                          ("eval_falls", 1), ("eval_every", 1)):
            _check(n, field, getattr(self, field), lo, 1e7)
        _check(n, "elites", self.elites, 1, self.population - 1)
        if self.fixed_falls and self.falls != self.eval_falls:
            raise ValueError(f"{n}.falls must equal eval_falls ({self.eval_falls}) with fixed_falls; got {self.falls}")
        _check(n, "init_pose_std", self.init_pose_std, 0.0, 3.0, lo_open=True)
        _check(n, "init_delay_std", self.init_delay_std, 0.0, 1.0, lo_open=True)
        _check(n, "init_pitch_std", self.init_pitch_std, 0.0, 1.5, lo_open=True)
        names = self.trigger.split(",") if isinstance(self.trigger, str) else ()
        if not names or any(t.strip() not in TRIGGERS for t in names):
            raise ValueError(f"{n}.trigger must be one of {TRIGGERS}, or one per stance, comma-separated; got "
                             f"{self.trigger!r}")
        for d in self.init_delays:
            _check(n, "init_delays", d, 0.0, 1.0)
        for d in self.init_pitch:
            _check(n, "init_pitch", d, 0.0, 3.2)
        if not self.init_delays or not self.init_pitch:
            raise ValueError(f"{n}.init_delays and init_pitch must name at least one value each")
        _check(n, "min_std", self.min_std, 0.0, 1.0)
        _check(n, "smoothing", self.smoothing, 0.0, 1.0, hi_open=True)
        _check(n, "tumble_penalty", self.tumble_penalty, 0.0, 100.0)
        _check(n, "head_weight", self.head_weight, 0.0, 10.0)
        _check(n, "head_contact_weight", self.head_contact_weight, 0.0, 100.0)
        _check(n, "pitch_limit", self.pitch_limit, 0.0, 6.3)
        _check(n, "pitch_weight", self.pitch_weight, 0.0, 100.0)
        _check(n, "duration_s", self.duration_s, self.random.push_s_max + 0.05, 10.0)


    def stance_triggers(self, n_stances: int) -> tuple[str, ...]:
        """(S,) each stance's trigger; refused if ``trigger`` names neither one nor ``n_stances``."""
        return tuple(stance_triggers(self.trigger, n_stances, f"{type(self).__name__}.trigger"))


@dataclasses.dataclass(frozen=True)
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
    largest window (part ``head`` of ``part_window_impulse``) + pitch weight x the torso's largest pitch past
    ``pitch_limit`` (N s)."""
    over_pitch = np.maximum(np.asarray(summary.max_torso_pitch) - cfg.pitch_limit, 0.0)
    return (np.asarray(summary.max_window_impulse) + cfg.tumble_penalty * summary.tumbled
            + cfg.head_weight * np.asarray(summary.peak_accel_g)
            + cfg.head_contact_weight * np.asarray(summary.part_window_impulse)[:, head]
            + cfg.pitch_weight * over_pitch)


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


@dataclasses.dataclass(frozen=True)
class SearchState:
    """Where a search stands (numpy; a checkpoint holds it)."""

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


def search(scene: Scene, kin: ik.Kinematics, cfg: ReflexConfig, state: SearchState | None = None,
           on_iteration=None, val=None) -> SearchState:
    """Run the cross-entropy method to ``cfg.iterations`` (from ``state``, a resumed search, if given). After every
    iteration ``on_iteration(state, metrics)`` is called (metrics: the iteration's figures, a dict); it is the only
    way back to the caller (progress, metrics file, checkpoint). ``val``: the pushed validation falls, if the caller
    has them already (``validation_falls``)."""
    n_st, n_gr = len(scene.spec.stances), kin.lo.shape[0]
    state = start_state(cfg, n_st, n_gr, scene) if state is None else state
    floor = cfg.min_std * initial(cfg, n_st, n_gr).std
    val = validation_falls(scene, cfg) if val is None else val
    for it in range(state.iteration, cfg.iterations):
        k_falls, k_sample = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), it))
        sims = val if cfg.fixed_falls else \
            falls.push_starts(scene, stance_starts(scene, k_falls, cfg.falls, cfg.random), cfg.random.push_s_max)[0]
        params = sample(state.gaussian, k_sample, cfg.population)
        summary = run_candidates(scene, kin, sims, params, cfg.falls, cfg)
        costs = cost(summary, cfg, head_part(scene)).reshape(n_st, cfg.population, cfg.falls).mean(-1)
        g = refit(state.gaussian, params, costs, cfg, floor)
        metrics = {"iteration": it + 1, "train_cost_mean": costs[:, 0].tolist(), "train_cost_best": costs.min(1).tolist(),
                   "std_pose": g.std[:, : cfg.keyframes * n_gr].mean(1).tolist()}
        best, best_cost = state.best, state.best_cost
        if (it + 1) % cfg.eval_every == 0 or it + 1 == cfg.iterations:
            fig = stance_figures(run_candidates(scene, kin, val, g.mean[:, None], cfg.eval_falls, cfg), cfg, n_st,
                                 head_part(scene))
            better = np.asarray(fig["cost"]) < best_cost
            best = np.where(better[:, None], g.mean, best)
            best_cost = np.where(better, fig["cost"], best_cost)
            metrics |= {f"val_{k}": v for k, v in fig.items()} | {"val_best_cost": best_cost.tolist()}
        state = SearchState(iteration=it + 1, gaussian=g, best=best, best_cost=best_cost)
        if on_iteration is not None:
            on_iteration(state, metrics)
    return state


def unplanned_validation(scene: Scene, cfg: ReflexConfig, val=None) -> dict:
    """The validation falls' figures under Unplanned (the baseline), per stance."""
    val = validation_falls(scene, cfg) if val is None else val
    summary, _ = falls.unplanned_falls(scene, val, duration_s=cfg.duration_s)
    return stance_figures(summary, cfg, len(scene.spec.stances), head_part(scene))
