"""MACE training (Algorithm 1 of Kumar, Ha & Liu 2017): replay buffer, rollouts, critic and actor updates.

One ``iteration`` is one pure function of the training state and a key: K
rollouts from N0 with Boltzmann expert selection and Gaussian actor noise, the
tuples into the buffer, then the critic TD updates (target networks,
y = min(r, gamma max_{j in succ(c')} V'_j(s')), y = r when done) and the
positive-TD (CACLA) actor regressions. Jitted whole by ``make_iteration``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from fallmace.config import LearnerConfig
from fallmace.infra import sharding
from fallmace.learning import mace
from fallmace.model.abstract import FallModel, FallState, action_box, fall_without_stopper, phase, reward
from fallmace.model.fall import STATE_FIELDS, PlannedFalls, Transitions, record
from fallmace.model.initial import StartDistribution, sample_initial_states


@struct.dataclass
class Buffer:
    """A ring buffer of transitions (capacity N)."""

    s: FallState
    """(N,) states."""
    action: jax.Array
    """(N, 3) taken actions (theta2, delta, rdot)."""
    part: jax.Array
    """(N,) chosen body part c (the expert)."""
    reward: jax.Array
    """(N,) r = 1 / (1 + j)."""
    next: FallState
    """(N,) next states."""
    done: jax.Array
    """(N,) the fall was over after the transition."""
    size: jax.Array
    ptr: jax.Array


def empty_buffer(capacity: int) -> Buffer:
    z = jnp.zeros(capacity, jnp.float32)
    s = FallState(c1=jnp.zeros(capacity, jnp.int32), theta1=z, dtheta1=z, r1=z, dr1=z, t=z)
    return Buffer(s=s, action=jnp.zeros((capacity, 3), jnp.float32), part=jnp.zeros(capacity, jnp.int32), reward=z,
                  next=s, done=jnp.zeros(capacity, bool), size=jnp.int32(0), ptr=jnp.int32(0))


def insert(buf: Buffer, s, action, part, rew, nxt, done, valid) -> Buffer:
    """Append the valid rows of a flat batch of transitions (overwriting the oldest when full)."""
    capacity = buf.reward.shape[0]
    rank = jnp.cumsum(valid) - 1
    slot = jnp.where(valid, (buf.ptr + rank) % capacity, capacity)  # capacity = out of range: dropped
    put = lambda old, new: old.at[slot].set(new.astype(old.dtype), mode="drop")  # noqa: E731
    n = valid.sum().astype(jnp.int32)
    return buf.replace(s=jax.tree.map(put, buf.s, s), action=put(buf.action, action), part=put(buf.part, part),
                       reward=put(buf.reward, rew), next=jax.tree.map(put, buf.next, nxt), done=put(buf.done, done),
                       size=jnp.minimum(buf.size + n, capacity), ptr=(buf.ptr + n) % capacity)


def insert_transitions(buf: Buffer, tr: Transitions) -> Buffer:
    """Append a time-major record's valid transitions, contact by contact."""
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731
    return insert(buf, jax.tree.map(flat, tr.s), flat(tr.action), flat(tr.part), flat(tr.reward), jax.tree.map(flat, tr.next),
                  flat(tr.done), flat(tr.valid))


def buffer_from_tuples(tuples: dict, capacity: int) -> Buffer:
    """A buffer seeded with experience tuples (``planner.experience``'s arrays)."""
    n = len(tuples["reward"])
    if n > capacity:
        raise ValueError(f"LearnerConfig.buffer_size ({capacity}) is smaller than the {n} seed tuples")
    state = lambda prefix: FallState(**{f: jnp.asarray(tuples[f"{prefix}_{f}"]) for f in STATE_FIELDS})  # noqa: E731
    return insert(empty_buffer(capacity), state("s"), jnp.asarray(tuples["action"]), jnp.asarray(tuples["part"]),
                  jnp.asarray(tuples["reward"]), state("next"), jnp.asarray(tuples["done"]), jnp.ones(n, bool))


@struct.dataclass
class TrainState:
    params: dict
    """{'critic': ..., 'actor': ...}."""
    target_critic: dict
    critic_opt: optax.OptState
    actor_opt: optax.OptState
    buffer: Buffer
    critic_steps: jax.Array
    """Critic updates so far (the target copy counts these)."""
    iteration: jax.Array


def optimizer(config: LearnerConfig) -> optax.GradientTransformation:
    return optax.adam(config.learning_rate)


def init_state(net: mace.MACE, config: LearnerConfig, key, seed_tuples: dict) -> TrainState:
    params = net.init(key)
    opt = optimizer(config)
    return TrainState(params=params, target_critic=jax.tree.map(jnp.copy, params["critic"]),
                      critic_opt=opt.init(params["critic"]), actor_opt=opt.init(params["actor"]),
                      buffer=buffer_from_tuples(seed_tuples, config.buffer_size),
                      critic_steps=jnp.int32(0), iteration=jnp.int32(0))


def temperature(config: LearnerConfig, iteration):
    """T falls linearly from temperature_start to temperature_floor over anneal_iterations."""
    frac = jnp.clip(iteration / config.anneal_iterations, 0.0, 1.0)
    return jnp.maximum(config.temperature_floor, config.temperature_start * (1.0 - frac))


# ----------------------------------------------------------------------------- rollouts


def policy_fall(net, model: FallModel, params, state: FallState, depth: int, key=None, temp=None, noise=0.0,
                unroll: bool = False):
    """A closed-loop fall under the policy: (its ``fall.Transitions``, time-major (depth, ...), max impulse, min reward).

    At each contact the policy picks the next part and action (greedy, or
    Boltzmann + noise with ``key``). When c1 has no successor the fall goes on
    with no stopper; that torso impulse is folded into the last transition.
    ``unroll``: the ``depth`` contacts as straight-line code, or a ``lax.scan`` (default: the same numbers, compiled
    about 4x faster on a CPU, ``benchmarks/train.py --jit-units``).
    """
    keys = jax.random.split(key, depth) if key is not None else None

    def step(carry, k):
        s, over, max_j = carry
        part, a, _ = mace.act(net, model, params, s, k, temp, noise)
        ends = ~over & (part < 0)  # no successor: the fall goes on with no stopper
        j_end, _ = fall_without_stopper(model, s)
        nxt, tr = phase(model, s, jnp.maximum(part, 0), a)
        valid = ~over & ~ends
        j = jnp.where(valid, tr.impulse, 0.0)
        max_j = jnp.maximum(max_j, jnp.where(valid, tr.impulse, jnp.where(ends, j_end, 0.0)))
        out = dict(s=s, action=a.as_array(), part=jnp.maximum(part, 0), reward=reward(j), next=nxt, done=tr.done,
                   valid=valid, ends=ends, end_reward=reward(j_end))
        s_new = jax.tree.map(lambda x, y: jnp.where(valid, x, y), nxt, s)
        return (s_new, over | ends | (valid & tr.done), max_j), out

    no = jnp.zeros(state.c1.shape, bool)
    carry0 = (state, no, jnp.zeros(state.c1.shape))
    if unroll:
        (_, over, max_j), out = _unrolled(step, carry0, [None] * depth if keys is None else list(keys))
    else:
        (_, over, max_j), out = jax.lax.scan(step, carry0, keys, length=depth)
    # Fold the no-stopper end into the transition before it.
    ends_next = jnp.concatenate([out["ends"][1:], jnp.zeros_like(out["ends"][:1])], 0)
    end_reward_next = jnp.concatenate([out["end_reward"][1:], jnp.ones_like(out["end_reward"][:1])], 0)
    rew = jnp.where(ends_next, jnp.minimum(out["reward"], end_reward_next), out["reward"])
    tr = Transitions(s=out["s"], action=out["action"], part=out["part"], reward=rew, next=out["next"],
                     done=out["done"] | ends_next, valid=out["valid"])
    return tr, max_j, reward(max_j)


@functools.partial(jax.jit, static_argnums=(0, 3))
def _greedy_plans(net, model, params, depth, state):
    tr, _, _ = policy_fall(net, model, params, state, depth)
    return jnp.where(tr.valid, tr.part, -1), tr.action


def greedy_falls(net, model: FallModel, params, state: FallState, depth: int) -> PlannedFalls:
    """The greedy policy's closed-loop falls from a (B,) batch, recorded as plans of ``depth`` contacts and replayed."""
    parts, actions = _greedy_plans(net, model, params, depth, jax.tree.map(jnp.asarray, state))
    return record(model, state, np.asarray(parts), np.asarray(actions))


def _unrolled(step, carry, xs: list):
    """``lax.scan``'s result, as straight-line code over a short Python list of inputs."""
    outs = []
    for x in xs:
        carry, out = step(carry, x)
        outs.append(out)
    return carry, jax.tree.map(lambda *ys: jnp.stack(ys), *outs)


# ----------------------------------------------------------------------------- updates


def td_target(net, model, config: LearnerConfig, target_critic, rew, nxt: FallState, done):
    """y = r if done, else min(r, gamma max_{j in succ(c')} V'_j(s')); y = r if c' has no successor."""
    v = mace.masked_values(model, net, target_critic, nxt)
    best = v.max(-1)
    return jnp.where(done | ~jnp.isfinite(best), rew, jnp.minimum(rew, config.discount * best))


def critic_loss(critic_params, net, model, config, target_critic, batch, weight=None):
    """Mean squared TD error over the minibatch (``weight`` (M,) is 1 for real rows, 0 for padding)."""
    s, a, c, r, nxt, done = batch
    y = td_target(net, model, config, target_critic, r, nxt, done)
    v = jnp.take_along_axis(mace.values(net, critic_params, s), c[:, None], -1)[:, 0]
    if weight is None:
        return jnp.mean((v - y) ** 2)
    return jnp.sum(weight * (v - y) ** 2) / jnp.sum(weight)


def actor_loss(actor_params, net, model, config, params, target_critic, batch, weight=None):
    """CACLA: regress the chosen expert's action toward the taken one where y > max_{succ(c1)} V(s)."""
    s, a, c, r, nxt, done = batch
    y = td_target(net, model, config, target_critic, r, nxt, done)
    positive = y > mace.masked_values(model, net, params["critic"], s).max(-1)
    if weight is not None:
        positive = positive & (weight > 0)
    raw = net.actors.apply({"params": actor_params}, net.features(s))
    raw_c = jnp.take_along_axis(raw, c[:, None, None], -2)[:, 0]
    lo, hi = action_box(model, s.c1, c)
    u_pred = (net.actor_gain * jnp.tanh(raw_c) + 1.0) / 2.0  # unclipped: the faces' targets are reached, not passed
    u_taken = jnp.clip((a - lo) / jnp.maximum(hi - lo, 1e-9), 0.0, 1.0)
    per = 0.5 * ((u_pred - u_taken) ** 2).sum(-1)
    share = positive.mean() if weight is None else positive.sum() / jnp.sum(weight)
    return jnp.sum(jnp.where(positive, per, 0.0)) / jnp.maximum(positive.sum(), 1), share


def sample(buf: Buffer, key, n: int, mesh):
    """A minibatch of ``n`` transitions, padded to a multiple of the mesh's devices and sharded over it:
    (batch, weight (1 for the ``n`` drawn rows, 0 on the padding))."""
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(buf.size, 1))
    size = sharding.padded_size(n, mesh)
    weight = jnp.concatenate([jnp.ones(n, jnp.float32), jnp.zeros(size - n, jnp.float32)])
    idx, weight = sharding.constrain_batch((sharding.pad_batch(idx, size), weight), mesh)
    take = lambda x: x[idx]  # noqa: E731
    batch = (jax.tree.map(take, buf.s), buf.action[idx], buf.part[idx], buf.reward[idx], jax.tree.map(take, buf.next),
             buf.done[idx])
    return sharding.constrain_batch(batch, mesh), weight


def iteration(net, model: FallModel, start: StartDistribution, config: LearnerConfig, depth: int, mesh, ts: TrainState, key,
              unroll: bool = False):
    """One training iteration: K rollouts, then critic and actor updates. Returns (state, metrics).

    The K rollouts and each minibatch are sharded over ``mesh`` (padded to a multiple of its devices; padded
    rollouts never enter the buffer, padded minibatch rows have weight 0); everything else is replicated.
    """
    k_start, k_roll, k_critic, k_actor = jax.random.split(key, 4)
    temp = temperature(config, ts.iteration)
    k = config.rollouts
    states, _ = sample_initial_states(start, k_start, (k,))
    states = sharding.constrain_batch(sharding.pad_batch(states, sharding.padded_size(k, mesh)), mesh)
    tr, _, min_reward = policy_fall(net, model, ts.params, states, depth, k_roll, temp, config.action_noise, unroll)
    real = jnp.arange(states.c1.shape[0]) < k  # (K_padded,) rows that are not padding
    new, metrics = update(net, model, config, mesh, ts, tr.replace(valid=tr.valid & real[None]), k_critic, k_actor)
    return new, {"temperature": temp, "rollout_reward": min_reward[:k].mean()} | metrics


def update(net, model: FallModel, config: LearnerConfig, mesh, ts: TrainState, tr: Transitions, k_critic, k_actor):
    """Algorithm 1's learning half: the valid rows of ``tr`` into the buffer, then ``config.critic_updates`` TD steps
    of the critic and ``config.actor_updates`` CACLA steps of the actor on minibatches of the buffer (whatever
    simulator the transitions came from: the abstract model or MJX). Returns (state, metrics)."""
    buf = insert_transitions(ts.buffer, tr)
    opt = optimizer(config)

    def critic_step(i, carry):
        params, target, opt_state, steps, loss_sum = carry
        batch, weight = sample(buf, jax.random.fold_in(k_critic, i), config.minibatch, mesh)
        loss, grad = jax.value_and_grad(critic_loss)(params, net, model, config, target, batch, weight)
        updates, opt_state = opt.update(grad, opt_state, params)
        params = optax.apply_updates(params, updates)
        steps = steps + 1
        target = jax.tree.map(lambda t, p: jnp.where(steps % config.target_every == 0, p, t), target, params)
        return params, target, opt_state, steps, loss_sum + loss

    critic, target, c_opt, steps, c_loss = jax.lax.fori_loop(
        0, config.critic_updates, critic_step, (ts.params["critic"], ts.target_critic, ts.critic_opt, ts.critic_steps, 0.0))
    params = {"critic": critic, "actor": ts.params["actor"]}

    def actor_step(i, carry):
        actor, opt_state, loss_sum, pos_sum = carry
        batch, weight = sample(buf, jax.random.fold_in(k_actor, i), config.minibatch, mesh)
        (loss, pos), grad = jax.value_and_grad(actor_loss, has_aux=True)(actor, net, model, config, params, target, batch, weight)
        updates, opt_state = opt.update(grad, opt_state, actor)
        return optax.apply_updates(actor, updates), opt_state, loss_sum + loss, pos_sum + pos

    actor, a_opt, a_loss, pos = jax.lax.fori_loop(0, config.actor_updates, actor_step,
                                                  (ts.params["actor"], ts.actor_opt, 0.0, 0.0))
    new = TrainState(params={"critic": critic, "actor": actor}, target_critic=target, critic_opt=c_opt, actor_opt=a_opt,
                     buffer=buf, critic_steps=steps, iteration=ts.iteration + 1)
    metrics = {"critic_loss": c_loss / max(config.critic_updates, 1), "actor_loss": a_loss / max(config.actor_updates, 1),
               "positive_td": pos / max(config.actor_updates, 1), "buffer_size": buf.size}
    return new, metrics


BUFFER_ROW_BYTES = 4 * (2 * len(STATE_FIELDS) + 3 + 3)
"""One buffer row: state and next state, the action, part, reward and done flag (bytes)."""


def memory_bytes(config: LearnerConfig, n_experts: int, depth: int, filter_candidates: int, seeds: int = 1) -> int:
    """Device memory of a training iteration (bytes, an estimate): the buffer (with the copy an insert makes), a
    minibatch through every expert's hidden layers forward and backward, and the rollouts' and evaluations' greedy
    queries over the action filter's candidates at each contact."""
    buffer = 2 * BUFFER_ROW_BYTES * config.buffer_size
    minibatch = 4 * 4 * config.minibatch * n_experts * (3 * mace.HIDDEN_ACTOR + mace.HIDDEN_CRITIC)
    queries = 64 * max(config.rollouts, config.eval_states) * depth * n_experts * max(filter_candidates, 1)
    return seeds * (buffer + minibatch + queries)


def make_iteration(net, model, start, config: LearnerConfig, depth: int, mesh=None, seeds: int = 0, chunk: int = 0,
                   unroll: bool = False):
    """The jitted iteration: (TrainState, key) -> (TrainState, metrics), sharded over ``mesh`` (default: every
    device of every process). With ``seeds`` > 0 it is vmapped over a leading axis of that many independent
    training states and keys (the PureJaxRL pattern). With ``chunk`` > 0 one call runs ``chunk`` iterations in a
    ``lax.scan``: (TrainState, keys (chunk, ...)) -> (TrainState, metrics stacked over the chunk). ``unroll``: the
    rollout's contacts as straight-line code or a scan (``policy_fall``)."""
    mesh = sharding.global_mesh() if mesh is None else mesh
    one = functools.partial(iteration, net, model, start, config, depth, mesh, unroll=unroll)
    fn = jax.vmap(one) if seeds else one
    if chunk:
        step = fn
        fn = lambda ts, keys: jax.lax.scan(step, ts, keys)  # noqa: E731
    return jax.jit(fn, donate_argnums=(0,), out_shardings=sharding.replicated(mesh))


def make_evaluate(net, model, depth: int, seeds: bool = False, mesh=None):
    """Jitted greedy evaluation: (params, states) -> (max impulse (B,), min reward (B,)); with ``seeds``, params
    carry a leading seed axis and so do the results. Results are replicated over ``mesh`` (default: all devices)."""
    mesh = sharding.global_mesh() if mesh is None else mesh

    def evaluate(params, states):
        _, max_j, min_r = policy_fall(net, model, params, states, depth)
        return max_j, min_r

    return jax.jit(jax.vmap(evaluate, in_axes=(0, None)) if seeds else evaluate, out_shardings=sharding.replicated(mesh))
