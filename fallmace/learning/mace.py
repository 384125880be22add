"""The MACE network (Peng et al. 2016, as used by Kumar, Ha & Liu 2017): n actor-critic experts.

Expert i is body part i (the first ``n_experts`` parts of the robot spec): its
critic V_i(s) estimates the return of using part i as the next contact, its
actor Pi_i(s) gives the action (theta2, delta, rdot) for it.

Input features (fixed from the robot spec, not learned): a one-hot of the
current contact c1 over all P parts, then theta1 / (pi/2), (r1 - r_mid) / r_half
over the kinematic tables' r range, dr1 / 0.1 m/s, (dtheta1 - 2) / 2 rad/s.
Critics: a shared Dense(32), then per critic Dense(32) and Dense(1); actors:
per expert three Dense(128) and Dense(3); tanh everywhere; ordinary dense
layers with biases. Actor outputs are squashed into the expert's action box
for the current contact: lo + (tanh(z) + 1)/2 (hi - lo); the chosen expert's
action then passes the action filter of ``fallmace.learning.action_filter``.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from fallmace.config import ActionFilterConfig
from fallmace.learning.action_filter import box_grid, candidates, filter_action, filter_action_outcome
from fallmace.model.abstract import Action, FallModel, FallState, action_box, phase, reward

HIDDEN_CRITIC = 32
HIDDEN_ACTOR = 128
ACTOR_LAYERS = 3


@struct.dataclass
class Features:
    """Fixed input normalisation of the network: the one-hot contact part, then each continuous state field as
    (value - mid) / half. Exported whole in ``policy.npz`` so that the numpy deployment applies the same numbers."""

    n_parts: int = struct.field(pytree_node=False)
    r_mid: float = struct.field(pytree_node=False)
    """Middle of the r1 axis of the kinematic tables (m)."""
    r_half: float = struct.field(pytree_node=False)
    """Half-width of the r1 axis (m)."""
    theta1_half: float = struct.field(pytree_node=False, default=math.pi / 2)
    """theta1 is scaled by this (rad; centred on 0)."""
    dr1_half: float = struct.field(pytree_node=False, default=0.1)
    """dr1 is scaled by this (m/s; centred on 0)."""
    dtheta1_mid: float = struct.field(pytree_node=False, default=2.0)
    """N0's mean angular velocity (rad/s)."""
    dtheta1_half: float = struct.field(pytree_node=False, default=2.0)
    """Scale of the angular velocity (rad/s)."""

    @property
    def size(self) -> int:
        return self.n_parts + 4

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __call__(self, s: FallState) -> jax.Array:
        onehot = jax.nn.one_hot(s.c1, self.n_parts)
        cont = jnp.stack([s.theta1 / self.theta1_half, (s.r1 - self.r_mid) / self.r_half, s.dr1 / self.dr1_half,
                          (s.dtheta1 - self.dtheta1_mid) / self.dtheta1_half], -1)
        return jnp.concatenate([onehot, cont], -1)


def make_features(model: FallModel) -> Features:
    lo, hi = float(model.table_lo[0]), float(model.table_hi[0])
    return Features(n_parts=model.n_parts, r_mid=(lo + hi) / 2, r_half=(hi - lo) / 2)


class ExpertDense(nn.Module):
    """n independent dense layers applied at once: (..., n, d_in) -> (..., n, d_out)."""

    n: int
    features: int

    @nn.compact
    def __call__(self, x):
        d_in = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(batch_axis=(0,)), (self.n, d_in, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.n, self.features))
        return jnp.einsum("...ni,nio->...no", x, kernel) + bias


class Critics(nn.Module):
    """(..., d) features -> (..., n) values."""

    n: int

    @nn.compact
    def __call__(self, x):
        h = jnp.tanh(nn.Dense(HIDDEN_CRITIC, name="shared")(x))
        h = jnp.broadcast_to(h[..., None, :], (*h.shape[:-1], self.n, HIDDEN_CRITIC))
        h = jnp.tanh(ExpertDense(self.n, HIDDEN_CRITIC, name="hidden")(h))
        return ExpertDense(self.n, 1, name="out")(h)[..., 0]


class Actors(nn.Module):
    """(..., d) features -> (..., n, 3) unsquashed actions."""

    n: int

    @nn.compact
    def __call__(self, x):
        h = jnp.broadcast_to(x[..., None, :], (*x.shape[:-1], self.n, x.shape[-1]))
        for i in range(ACTOR_LAYERS):
            h = jnp.tanh(ExpertDense(self.n, HIDDEN_ACTOR, name=f"hidden{i}")(h))
        return ExpertDense(self.n, 3, name="out")(h)


@struct.dataclass
class MACE:
    """The network's fixed parts: features, the experts' boxes, and the graph mask."""

    features: Features
    n_experts: int = struct.field(pytree_node=False)
    action_filter: ActionFilterConfig = struct.field(pytree_node=False, default=ActionFilterConfig())
    """The action filter applied to the chosen expert's action (``fallmace.learning.action_filter``)."""
    actor_gain: float = struct.field(pytree_node=False, default=1.0)
    """The actors' squash gain (``LearnerConfig.actor_gain``)."""

    @property
    def critics(self) -> Critics:
        return Critics(self.n_experts)

    @property
    def actors(self) -> Actors:
        return Actors(self.n_experts)

    def init(self, key) -> dict:
        x = jnp.zeros((1, self.features.size))
        kc, ka = jax.random.split(key)
        return {"critic": self.critics.init(kc, x)["params"], "actor": self.actors.init(ka, x)["params"]}


def make_mace(model: FallModel, n_experts: int, action_filter: ActionFilterConfig = ActionFilterConfig(),
              actor_gain: float = 1.0) -> MACE:
    return MACE(features=make_features(model), n_experts=n_experts, action_filter=action_filter,
                actor_gain=float(actor_gain))


def unit_action(net: MACE, raw):
    """Actor outputs -> their place in the box, in [0, 1]: (g tanh(z) + 1) / 2, clipped where the gain g > 1."""
    if net.actor_gain == 1.0:
        return (jnp.tanh(raw) + 1.0) / 2.0
    return jnp.clip((net.actor_gain * jnp.tanh(raw) + 1.0) / 2.0, 0.0, 1.0)


def parameter_count(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


def values(net: MACE, critic_params, state: FallState) -> jax.Array:
    """(..., n) critic values V_i(s)."""
    return net.critics.apply({"params": critic_params}, net.features(state))


def successor_mask(model: FallModel, net: MACE, c1) -> jax.Array:
    """(..., n) bool: expert i's body part is a successor of c1 in the contact graph."""
    return model.successors[c1][..., : net.n_experts]


def masked_values(model, net, critic_params, state):
    """Values with non-successors at -inf."""
    return jnp.where(successor_mask(model, net, state.c1), values(net, critic_params, state), -jnp.inf)


def squash(model: FallModel, net: MACE, c1, raw):
    """Unsquashed actor outputs (..., n, 3) -> actions in each expert's box for c1: (..., n, 3)."""
    lo, hi = action_box(model, c1[..., None], jnp.arange(net.n_experts))
    return lo + unit_action(net, raw) * (hi - lo)


def actions(net: MACE, model: FallModel, actor_params, state: FallState) -> jax.Array:
    """(..., n, 3) every expert's action (theta2, delta, rdot), inside its box."""
    raw = net.actors.apply({"params": actor_params}, net.features(state))
    return squash(model, net, state.c1, raw)


def boltzmann_probabilities(v, mask, temperature):
    """P_i proportional to exp((V_i - V_max) / T) over the masked experts; zeros where masked out."""
    v = jnp.where(mask, v, -jnp.inf)
    top = jnp.max(jnp.where(mask, v, -1e30), -1, keepdims=True)
    w = jnp.where(mask, jnp.exp((v - top) / temperature), 0.0)
    return w / jnp.maximum(w.sum(-1, keepdims=True), 1e-30)


def act(net: MACE, model: FallModel, params, state: FallState, key=None, temperature=None, noise: float = 0.0,
        rescue: bool = True):
    """Choose the next body part and action of each state.

    Greedy (``key`` None): the successor with the highest critic. Otherwise the
    expert is drawn with Boltzmann probabilities at ``temperature`` and Gaussian
    noise of ``noise`` x the range is added to its action, clipped to the box.
    Then the action filter (``net.action_filter``) makes an infeasible action feasible
    where a feasible one lies near it; a greedy query with the filter's ``fallback`` avoids a torso impact where
    another expert's action, or with ``rescue`` another action of a successor's whole box, does (``_safe_choice``).
    Returns (part (...,) int32, -1 where c1 has no successor; Action; values (..., n)).
    """
    mask = successor_mask(model, net, state.c1)
    v = values(net, params["critic"], state)
    acts = actions(net, model, params["actor"], state)
    if key is None:
        part = jnp.argmax(jnp.where(mask, v, -jnp.inf), -1)
    else:
        k_sel, k_noise = jax.random.split(key)
        probs = boltzmann_probabilities(v, mask, temperature)
        part = jax.random.categorical(k_sel, jnp.log(jnp.maximum(probs, 1e-30)), -1)
    if key is None and net.action_filter.fallback:
        part, action = _safe_choice(net, model, state, mask, v, acts, params["critic"] if rescue else None)
    else:
        chosen = jnp.take_along_axis(acts, part[..., None, None], -2)[..., 0, :]
        if key is not None and noise > 0:
            lo, hi = action_box(model, state.c1, part)
            chosen = jnp.clip(chosen + noise * (hi - lo) * jax.random.normal(k_noise, chosen.shape), lo, hi)
        action = Action.from_array(chosen)
        if net.action_filter.window > 0:
            action, _ = filter_action(model, net.action_filter, state, part, action)
    if key is None and net.action_filter.refine_window > 0:
        action = refine(net, model, params["critic"], state, part, action)
    part = jnp.where(mask.any(-1), part, -1).astype(jnp.int32)
    return part, action, v


def one_step_score(net: MACE, model: FallModel, critic_params, nxt: FallState, tr):
    """A candidate action's one-step value, the rescue's and the refinement's score: its contact's reward where the
    abstract model ends the fall there, else min(reward, max_j V_j(s')) over the next state's successors (-inf
    where it has none); -inf where the action is not safe (infeasible, or the body lies flat before the stopper
    lands). ``nxt`` and ``tr``: ``phase``'s next states and transitions."""
    r = reward(tr.impulse)
    score = jnp.where(tr.done, r, jnp.minimum(r, jnp.max(masked_values(model, net, critic_params, nxt), -1)))
    return jnp.where(tr.feasible & ~tr.failed, score, -jnp.inf)


def refine(net: MACE, model: FallModel, critic_params, state: FallState, part, action: Action) -> Action:
    """``ActionFilterConfig.refine_window``: each state's action for contact ``part`` (...,) replaced by the best of
    the refine_n x refine_n grid of (theta2, delta) around it (clipped to the box, rdot kept), by
    ``one_step_score``; the action itself (the middle candidate) stands unless another scores higher, ties going
    to the first in (delta, theta2) order. Where ``part`` is -1 the action is returned as it is."""
    cfg = net.action_filter
    grid_cfg = dataclasses.replace(cfg, window=cfg.refine_window, n_theta2=cfg.refine_n, n_delta=cfg.refine_n)
    c2 = jnp.maximum(part, 0)
    theta2, delta, _ = candidates(model, grid_cfg, state.c1, c2, action)  # (..., 1, n), (..., n, 1)
    grid = lambda x: jnp.asarray(x)[..., None, None]  # noqa: E731
    nxt, tr = phase(model, jax.tree.map(grid, state), grid(c2), Action(theta2, delta, grid(action.rdot)))
    n = cfg.refine_n
    score = one_step_score(net, model, critic_params, nxt, tr).reshape(*tr.feasible.shape[:-2], n * n)
    best = jnp.argmax(score, -1)
    middle = (n // 2) * n + n // 2
    better = (part >= 0) & (jnp.take_along_axis(score, best[..., None], -1)[..., 0] > score[..., middle])
    pick = lambda x: jnp.take_along_axis(jnp.broadcast_to(x, tr.feasible.shape).reshape(score.shape),  # noqa: E731
                                         best[..., None], -1)[..., 0]
    return Action(theta2=jnp.where(better, pick(theta2), action.theta2), delta=jnp.where(better, pick(delta), action.delta),
                  rdot=action.rdot)


def _safe_choice(net: MACE, model: FallModel, state: FallState, mask, v, acts, critic_params=None):
    """The greedy choice with the fallback of ``ActionFilterConfig.fallback``: every expert's filtered action and its
    one contact phase in the abstract model; the best-valued successor whose phase neither is infeasible nor lays the
    body flat (a torso impact). Where no successor's is safe and ``critic_params`` are given, the rescue search
    (``_rescue``); where that finds nothing either, the plain greedy choice. Returns (part (...,), Action (...,)).

    The greedy expert's own filtered action is tried first; only if some state's is not safe are all experts' tried,
    and only if some state has no safe expert the rescue (``lax.cond``: the usual query pays for one candidate grid)."""
    greedy = jnp.argmax(jnp.where(mask, v, -jnp.inf), -1)
    chosen = Action.from_array(jnp.take_along_axis(acts, greedy[..., None, None], -2)[..., 0, :])
    # The filter's candidate phases give the chosen candidate's outcome: no second phase of the filtered action.
    a_greedy, feasible, failed = filter_action_outcome(model, net.action_filter, state, greedy, chosen)
    settled = ~mask.any(-1) | (feasible & ~failed)  # no successor, or the greedy choice is safe: it stands

    def every_expert():
        experts = jnp.arange(net.n_experts)
        each = jax.tree.map(lambda x: x[..., None], state)  # (..., 1) against the experts' axis
        a_all, feasible, failed = filter_action_outcome(model, net.action_filter, each, experts, Action.from_array(acts))
        safe = mask & feasible & ~failed
        part = jnp.where(safe.any(-1), jnp.argmax(jnp.where(safe, v, -jnp.inf), -1), greedy)
        pick = lambda x: jnp.take_along_axis(x, part[..., None], -1)[..., 0]  # noqa: E731
        action = jax.tree.map(pick, a_all)
        if critic_params is None:
            return part, action
        stuck = mask.any(-1) & ~safe.any(-1)

        def rescued():
            found, r_part, r_action = _rescue(net, model, critic_params, state, mask, stuck)
            use = stuck & found
            return jnp.where(use, r_part, part), jax.tree.map(lambda a, b: jnp.where(use, a, b), r_action, action)

        return jax.lax.cond(jnp.any(stuck), rescued, lambda: (part, action))

    return jax.lax.cond(jnp.all(settled), lambda: (greedy, a_greedy), every_expert)


RESCUE_CHUNK = 16
"""Stuck states per vectorised chunk of the rescue search: its grid and the critics on every candidate's next state
take about 14 MB a state, so the stuck states of a large batch are searched in chunks."""


def _rescue(net: MACE, model: FallModel, critic_params, state: FallState, mask, stuck):
    """The fallback's last resort, for the states where no successor's filtered action is safe (``stuck``): each
    successor's whole (theta2, delta, rdot) box on the rescue grid (``action_filter.box_grid``) in one contact phase;
    of the safe candidates (feasible, the body not flat before the stopper lands) the one of the highest one-step
    value: its reward where the model ends the fall at that contact, else min(reward, max_j V_j(s')).

    Returns (found (...,), part (...,) int32, Action (...,)), found False where not stuck; ties go to the first in
    (expert, rdot, delta, theta2) order. Only the stuck states are searched, ``RESCUE_CHUNK`` at a time."""
    shape = mask.shape[:-1]
    flat = jax.tree.map(lambda x: jnp.broadcast_to(x, shape).reshape(-1), state)
    masks = mask.reshape(-1, mask.shape[-1])
    want = jnp.broadcast_to(stuck, shape).reshape(-1)
    b, c = want.shape[0], RESCUE_CHUNK
    n = jnp.sum(want)
    order = jnp.argsort(~want, stable=True)  # the stuck states first, in batch order
    order = jnp.concatenate([order, jnp.zeros((-b) % c, order.dtype)])
    one = jax.vmap(lambda s, m: _rescue_one(net, model, critic_params, s, m))

    def chunk(k, out):
        rows = jax.lax.dynamic_slice(order, (k * c,), (c,))
        found, part, action = one(jax.tree.map(lambda x: x[rows], flat), masks[rows])
        rows = jnp.where(k * c + jnp.arange(c) < n, rows, b)  # past the stuck ones: dropped
        return jax.tree.map(lambda o, x: o.at[rows].set(x, mode="drop"), out, (found, part, action))

    zeros = jnp.zeros(b, jnp.float32)
    out = (jnp.zeros(b, bool), jnp.zeros(b, jnp.int32), Action(zeros, zeros, zeros))
    out = jax.lax.fori_loop(0, (n + c - 1) // c, chunk, out)
    return jax.tree.map(lambda x: x.reshape(shape), out)


def _rescue_one(net: MACE, model: FallModel, critic_params, state: FallState, mask):
    """``_rescue`` of one state (no batch axes)."""
    experts = jnp.arange(net.n_experts)
    theta2, delta, rdot = box_grid(model, state.c1, experts)  # (n, 1, 1, T), (n, 1, D, 1), (R, 1, 1)
    nxt, tr = phase(model, state, experts[:, None, None, None], Action(theta2, delta, rdot))
    score = jnp.where(mask[:, None, None, None], one_step_score(net, model, critic_params, nxt, tr), -jnp.inf)
    flat = lambda x: jnp.broadcast_to(x, tr.feasible.shape).reshape(-1)  # noqa: E731
    score = flat(score)
    best = jnp.argmax(score)
    pick = lambda x: flat(x)[best]  # noqa: E731
    part = pick(experts[:, None, None, None]).astype(jnp.int32)
    return jnp.isfinite(score[best]), part, Action(pick(theta2), pick(delta), pick(rdot))
