"""A compact PPO (Schulman et al. 2017) in the PureJaxRL style: the trainer of ``fallmace ppo`` by default.

Why not Brax's PPO alone: on the 2-core CPU this project is tested on (jaxlib
0.10.2), Brax's trainer hangs in jaxlib's batched LAPACK kernels (docs/rl.md);
the same MJX step under plain ``jit``/``vmap``/``scan`` does not. So the training
loop is written here with those alone, and ``--trainer brax`` keeps Brax's PPO
for machines where it runs (``fallmace.rl.ppo``).

It is Brax's PPO in shape, so that both trainers share one export, controller and
evaluation: a tanh-squashed diagonal Gaussian policy and a value function (swish
MLPs whose layers are named ``hidden_<i>``), a running observation normaliser
(mean and std), generalised advantage estimation, the clipped surrogate
objective with an entropy bonus, and Brax's batch layout (each update collects
``batch_size * num_minibatches`` segments of ``unroll_length`` control steps,
then ``num_updates_per_batch`` epochs of ``num_minibatches`` minibatches).
Differences: an ended fall restarts from a pool of fresh starts drawn at each
evaluation interval (Brax returns each environment to its first start), and the
normalised observation is clipped to +-``OBS_CLIP``.

A run (``Trainer.segment``, driven by ``rl.training.run_ppo``'s host loop)
alternates jitted rollouts and jitted updates, and ``num_evals`` times
evaluates the deterministic policy on one fixed set of ``num_eval_envs`` falls.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from fallmace.rl.config import PPOConfig

OBS_CLIP = 10.0
"""Normalised observations are clipped to +-this (a flag constant in training cannot blow up the first layer)."""
STD_MIN = 1e-2
"""Floor of the normaliser's std (observation units)."""
SCALE_MIN = 1e-3
"""Floor of the policy Gaussian's std (pre-tanh action units), as Brax's ``NormalTanhDistribution``."""
EVAL_SEED = 1_000_003
"""``fold_in`` of the run's seed that gives the fixed evaluation falls (disjoint from the training draws)."""
CPU_CHUNK = 32
"""On the CPU, a batch of environments is stepped in chunks of at most this many (``lax.map`` over vmapped chunks).
jaxlib 0.10's batched LAPACK kernels (the Cholesky factorisations of MJX's step) split a large batch over the
intra-op thread pool and block on it; two of them running at once on a 2-thread pool deadlock (seen at 64 falls
per call, never at 32 or fewer). Chunks small enough to run inline avoid it; GPUs step the whole batch at once."""


def batched(f, chunk: int | None):
    """``f`` mapped over the leading axis (n) of its arguments: ``vmap``, or where n > ``chunk`` a ``lax.map`` over
    vmapped chunks of the largest divisor of n that is at most ``chunk``."""
    vf = jax.vmap(f)
    if chunk is None:
        return vf

    def mapped(*xs):
        n = jax.tree.leaves(xs)[0].shape[0]
        if n <= chunk:
            return vf(*xs)
        c = max(d for d in range(1, chunk + 1) if n % d == 0)
        split = jax.tree.map(lambda x: x.reshape((n // c, c) + x.shape[1:]), xs)
        out = jax.lax.map(lambda x: vf(*x), split)
        return jax.tree.map(lambda y: y.reshape((n,) + y.shape[2:]), out)

    return mapped


class MLP(nn.Module):
    """Dense layers ``hidden_0 ..`` with swish between them (Brax's ``networks.MLP`` layout)."""

    sizes: tuple[int, ...]

    @nn.compact
    def __call__(self, x):
        for i, size in enumerate(self.sizes):
            x = nn.Dense(size, name=f"hidden_{i}", kernel_init=nn.initializers.lecun_uniform())(x)
            if i < len(self.sizes) - 1:
                x = nn.swish(x)
        return x


@struct.dataclass
class Normalizer:
    """Running mean and variance of the observations (Chan et al.'s parallel update)."""

    count: jax.Array
    mean: jax.Array
    """(O,)"""
    summed_var: jax.Array
    """(O,) the sum of squared deviations."""
    std: jax.Array
    """(O,) sqrt(summed_var / count), floored at ``STD_MIN``."""


@struct.dataclass
class TrainState:
    """Everything a run continues from (the checkpoint)."""

    policy: dict
    value: dict
    normalizer: Normalizer
    opt_state: optax.OptState
    step: jax.Array
    """Environment (control) steps so far."""
    key: jax.Array


def normalizer_init(size: int) -> Normalizer:
    z = jnp.zeros(size, jnp.float32)
    return Normalizer(count=jnp.float32(0.0), mean=z, summed_var=z, std=jnp.ones(size, jnp.float32))


def normalizer_update(n: Normalizer, obs) -> Normalizer:
    """``n`` updated with the observations ``obs`` (..., O)."""
    x = obs.reshape(-1, obs.shape[-1])
    m = jnp.float32(x.shape[0])
    count = n.count + m
    batch_mean = x.mean(0)
    delta = batch_mean - n.mean
    mean = n.mean + delta * m / count
    summed_var = n.summed_var + ((x - batch_mean) ** 2).sum(0) + delta**2 * n.count * m / count
    std = jnp.maximum(jnp.sqrt(summed_var / count), STD_MIN)
    return Normalizer(count=count, mean=mean, summed_var=summed_var, std=std)


def normalize(n: Normalizer, obs):
    return jnp.clip((obs - n.mean) / n.std, -OBS_CLIP, OBS_CLIP)


def _networks(cfg: PPOConfig, action_size: int):
    return MLP(tuple(cfg.policy_hidden) + (2 * action_size,)), MLP(tuple(cfg.value_hidden) + (1,))


def optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))


def init_state(env, cfg: PPOConfig, key) -> TrainState:
    """Fresh parameters, normaliser and optimiser state for ``env`` (``observation_size``, ``action_size``)."""
    policy_net, value_net = _networks(cfg, env.action_size)
    k_pol, k_val, k_run = jax.random.split(key, 3)
    dummy = jnp.zeros((env.observation_size,), jnp.float32)
    policy, value = policy_net.init(k_pol, dummy), value_net.init(k_val, dummy)
    last = f"hidden_{len(cfg.policy_hidden)}"  # the output layer: near zero, the initial policy holds the start pose
    scaled = jax.tree.map(lambda x: x * cfg.policy_init_scale, policy["params"][last])
    policy = {**policy, "params": {**policy["params"], last: scaled}}
    return TrainState(policy=policy, value=value, normalizer=normalizer_init(env.observation_size),
                      opt_state=optimizer(cfg).init((policy, value)), step=jnp.int32(0), key=k_run)


def gaussian(policy_net, params, obs_n):
    """(loc, scale) (..., nu) of the pre-tanh Gaussian."""
    out = policy_net.apply(params, obs_n)
    loc, raw = jnp.split(out, 2, axis=-1)
    return loc, jax.nn.softplus(raw) + SCALE_MIN


def log_prob(u, loc, scale):
    """Log density of the pre-tanh sample ``u`` (the tanh's Jacobian cancels in PPO's ratio)."""
    return jnp.sum(-0.5 * ((u - loc) / scale) ** 2 - jnp.log(scale) - 0.5 * math.log(2 * math.pi), axis=-1)


def entropy(scale):
    return jnp.sum(0.5 + 0.5 * math.log(2 * math.pi) + jnp.log(scale), axis=-1)


def gae(rewards, dones, values, last_value, gamma: float, lam: float):
    """(advantages, value targets), each (T, N), from rewards, dones, values (T, N) and the bootstrap (N,)."""

    def back(carry, x):
        adv, next_value = carry
        r, d, v = x
        delta = r + gamma * next_value * (1.0 - d) - v
        adv = delta + gamma * lam * (1.0 - d) * adv
        return (adv, v), adv

    _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value), (rewards, dones, values), reverse=True)
    return adv, adv + values


def first_episode(dones):
    """(T, N) mask of each environment's first episode in a rollout whose ended falls restart: the steps up to and
    including its first end (``dones`` (T, N), numpy)."""
    return np.cumsum(np.concatenate([np.zeros_like(dones[:1]), dones[:-1]]), axis=0) == 0


def _tree_take(tree, idx):
    """Entries ``idx`` of a batch ``tree`` (its ``obs`` has the batch's leading axis); a leaf without that axis (MJX
    Warp's shared contact buffers) is kept as it is."""
    n = tree.obs.shape[0]
    return jax.tree.map(lambda x: x[idx] if x.shape[:1] == (n,) else x, tree)


def _tree_where(mask, a, b):
    """``a`` where ``mask`` (n,), else ``b``, leaf by leaf over the leading (env) axis; a leaf without that axis (MJX
    Warp's contact buffers, shared by all worlds and rebuilt every step) is ``b``'s."""
    def pick(x, y):
        if x.shape[:1] != mask.shape:
            return y
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree.map(pick, a, b)


class Trainer:
    """PPO of ``cfg`` on ``env`` (a ``FallEnv`` or anything with its ``reset``/``step``/sizes/``episode_steps``).

    Three jitted functions, each compiled once: ``reset`` (a batch of starts), ``collect`` (a rollout of
    ``horizon`` control steps, stochastic or deterministic) and ``learn`` (advantages and the epochs of minibatch
    SGD). Evaluation reuses ``collect``, so the MJX step is compiled twice in all (the push phase and the control
    period); on a CPU that compilation, not the stepping, is most of a small run's time.
    """

    def __init__(self, env, cfg: PPOConfig):
        self.env, self.cfg = env, cfg
        self.policy_net, self.value_net = _networks(cfg, env.action_size)
        self.opt = optimizer(cfg)
        self.horizon = cfg.batch_size * cfg.num_minibatches // cfg.num_envs * cfg.unroll_length
        """Control steps per update and environment (Brax's batch layout)."""
        self.steps_per_update = self.horizon * cfg.num_envs
        # Warp's worlds share their contact buffers, which a lax.map over chunks cannot split: one vmap for it.
        warp = getattr(getattr(env, "scene", None), "impl", "jax") == "warp"  # any Brax-shaped env trains too
        self.chunk = CPU_CHUNK if jax.default_backend() == "cpu" and not warp else None
        self.step_batch = batched(env.step, self.chunk)
        self.curriculum = getattr(getattr(env, "config", None), "curriculum", None)
        if self.curriculum is not None and self.curriculum.active:  # the starts of a curriculum's progress p
            reset_at = jax.jit(lambda keys, p: batched(lambda k: env.reset(k, p), self.chunk)(keys))
            self.reset = lambda keys, p=1.0: reset_at(keys, jnp.float32(p))
        else:
            reset = jax.jit(batched(env.reset, self.chunk))
            self.reset = lambda keys, p=1.0: reset(keys)
        """(keys (n,), progress p) -> n fresh starts at the curriculum's p (1: the full ranges)."""
        self.collect = jax.jit(self._collect)
        self.learn = jax.jit(self._learn)

    def progress(self, step: int) -> float:
        """The curriculum's p at environment step ``step`` (1 without one)."""
        if self.curriculum is None:
            return 1.0
        return self.curriculum.progress(step, self.cfg.num_timesteps)

    def updates_left(self, step: int) -> int:
        return max(0, math.ceil((self.cfg.num_timesteps - step) / self.steps_per_update))

    # --- a run: num_evals segments of updates, each ending with an evaluation ---------------------------------------
    def eval_bounds(self) -> np.ndarray:
        """The update counts at which a run evaluates: 0, then ``num_evals`` points (fewer where the run has fewer
        updates) up to the run's total."""
        total = self.updates_left(0)
        return np.unique(np.linspace(0, total, self.cfg.num_evals + 1).round().astype(int))

    def segments(self) -> int:
        """How many evaluation segments a run has (``eval_bounds`` less its 0)."""
        return len(self.eval_bounds()) - 1

    def baseline(self, ts: TrainState, starts) -> dict[str, float]:
        """The evaluation of a run's starting policy on ``starts``, with the same falls under zero actions (the
        start pose held, Unplanned) as ``unplanned_*``: a run's row 0."""
        held = ts.replace(policy=jax.tree.map(jnp.zeros_like, ts.policy))
        return self.evaluate(ts, starts) | {f"unplanned_{k}": v for k, v in self.evaluate(held, starts).items()}

    def segment(self, ts: TrainState, i: int, starts, stop: Callable[[], bool] | None = None):
        """The updates of segment ``i`` that ``ts`` has not done yet, then the evaluation on ``starts``: (state,
        metrics), metrics None where ``stop()`` said True before the segment's last update (the state is then where
        the updates stopped; the next call goes on from there)."""
        lo, hi = self.eval_bounds()[i: i + 2]
        done = lambda ts: self.updates_left(0) - self.updates_left(int(ts.step))  # noqa: E731  (updates so far)
        mean_return = float("nan")
        if hi > max(lo, done(ts)):
            ts, mean_return = self.run_updates(ts, int(hi - max(lo, done(ts))), stop=stop)
        if done(ts) < hi:
            return ts, None
        return ts, self.evaluate(ts, starts) | {"train_return": mean_return, "progress": self.progress(int(ts.step))}

    def _collect(self, ts: TrainState, env_state, pool, key, explore):
        """``horizon`` control steps of the batch ``env_state``; an ended fall restarts from a random entry of
        ``pool`` (a batch of starts). ``explore`` 1: sampled actions, 0: the deterministic policy (tanh of the mean).
        Returns (env_state, (obs, pre-tanh actions, log-probs, rewards, dones, metrics)), each (horizon, N, ...)."""
        n = env_state.obs.shape[0]

        def step(state, k):
            k_act, k_pick = jax.random.split(k)
            loc, scale = gaussian(self.policy_net, ts.policy, normalize(ts.normalizer, state.obs))
            u = loc + explore * scale * jax.random.normal(k_act, loc.shape)
            nxt = self.step_batch(state, jnp.tanh(u))
            fresh = _tree_take(pool, jax.random.randint(k_pick, (n,), 0, pool.obs.shape[0]))
            done = nxt.done > 0
            out = (state.obs, u, log_prob(u, loc, scale), nxt.reward, done.astype(jnp.float32), nxt.metrics)
            return _tree_where(done, fresh, nxt), out

        return jax.lax.scan(step, env_state, jax.random.split(key, self.horizon))

    def _loss(self, params, batch):
        cfg = self.cfg
        policy, value = params
        obs_n, u, logp_old, adv, target = batch
        loc, scale = gaussian(self.policy_net, policy, obs_n)
        ratio = jnp.exp(log_prob(u, loc, scale) - logp_old)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clipping_epsilon, 1 + cfg.clipping_epsilon) * adv)
        v = self.value_net.apply(value, obs_n)[..., 0]
        value_loss = 0.5 * jnp.mean((v - target) ** 2)
        return -surrogate.mean() + 0.5 * value_loss - cfg.entropy_cost * entropy(scale).mean()

    def _learn(self, ts: TrainState, traj, last_obs, key, policy_on):
        """One PPO update from a stochastic ``collect``'s trajectory and the observation after it; ``policy_on`` 0
        holds the policy (its gradients zeroed, its observation normaliser unchanged: the value alone learns), 1 trains
        both and updates the normaliser."""
        cfg = self.cfg
        obs, u, logp, rewards, dones, _ = traj
        obs_n = normalize(ts.normalizer, obs)
        values = self.value_net.apply(ts.value, obs_n)[..., 0]
        last = self.value_net.apply(ts.value, normalize(ts.normalizer, last_obs))[..., 0]
        adv, target = gae(cfg.reward_scaling * rewards, dones, values, last, cfg.discounting, cfg.gae_lambda)
        data = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), (obs_n, u, logp, adv, target))
        size = data[0].shape[0] // cfg.num_minibatches

        def epoch(carry, k):
            def minibatch(carry, idx):
                params, opt_state = carry
                grads = jax.grad(self._loss)(params, jax.tree.map(lambda x: x[idx], data))
                grads = (jax.tree.map(lambda g: g * policy_on, grads[0]), grads[1])
                updates, opt_state = self.opt.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), None

            perm = jax.random.permutation(k, data[0].shape[0])[: size * cfg.num_minibatches]
            return jax.lax.scan(minibatch, carry, perm.reshape(cfg.num_minibatches, size))[0], None

        (params, opt_state), _ = jax.lax.scan(epoch, ((ts.policy, ts.value), ts.opt_state),
                                              jax.random.split(key, cfg.num_updates_per_batch))
        normalizer = jax.tree.map(lambda new, old: jnp.where(policy_on > 0, new, old),
                                  normalizer_update(ts.normalizer, obs), ts.normalizer)  # held with the policy
        return ts.replace(policy=params[0], value=params[1], opt_state=opt_state, normalizer=normalizer,
                          step=ts.step + self.steps_per_update)

    def run_updates(self, ts: TrainState, n_updates: int, pool=None, stop: Callable[[], bool] | None = None):
        """``n_updates`` updates, every environment starting from ``pool`` (a batch of ``num_envs`` starts; default: a
        fresh draw): (state, mean return of the falls that ended). ``stop()``, asked after each update (which is then
        waited for), ends them early where it says True. A fresh pool is drawn at the curriculum's progress of the
        first update (``progress``). Updates that start before ``cfg.value_warmup_steps`` train
        the value alone; the optimiser starts afresh after the last of them."""
        key, k_pool = jax.random.split(ts.key)
        if pool is None:
            pool = self.reset(jax.random.split(k_pool, self.cfg.num_envs), self.progress(int(ts.step)))
        env_state, returns, ended = pool, 0.0, 0.0
        step = int(ts.step)
        for _ in range(n_updates):
            key, k_col, k_learn = jax.random.split(key, 3)
            env_state, traj = self.collect(ts, env_state, pool, k_col, 1.0)
            warmup = step < self.cfg.value_warmup_steps
            ts = self.learn(ts, traj, env_state.obs, k_learn, 0.0 if warmup else 1.0)
            step += self.steps_per_update
            if warmup and step >= self.cfg.value_warmup_steps:  # the policy learns from here: fresh Adam moments
                ts = ts.replace(opt_state=self.opt.init((ts.policy, ts.value)))
            returns, ended = returns + traj[3].sum(), ended + traj[4].sum()  # on the device: no sync per update
            if stop is not None:
                jax.block_until_ready(ts.step)  # the update has run: a stop asked now ends the run here
                if stop():
                    break
        return ts.replace(key=key), float(returns) / max(float(ended), 1.0)

    # --- evaluation: the deterministic policy on fixed falls ---------------------------------------------------------
    def eval_starts(self):
        """The fixed evaluation falls (``num_eval_envs`` starts, from the seed, disjoint from training's)."""
        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), EVAL_SEED)
        return self.reset(jax.random.split(key, self.cfg.num_eval_envs))

    def evaluate(self, ts: TrainState, starts) -> dict[str, float]:
        """Means over the falls ``starts`` of each episode's max impulse, head peak, tumble flag and return (Brax's
        ``eval/episode_*`` names), the deterministic action (tanh of the mean) throughout, each fall counted up to
        its end."""
        env_state, chunks = starts, []
        for _ in range(math.ceil(self.env.episode_steps / self.horizon)):
            env_state, traj = self.collect(ts, env_state, starts, jax.random.PRNGKey(0), 0.0)
            chunks.append(jax.device_get((traj[3], traj[4], traj[5])))
        rewards, dones = (np.concatenate([c[i] for c in chunks])[: self.env.episode_steps] for i in (0, 1))
        metrics = {k: np.concatenate([c[2][k] for c in chunks])[: self.env.episode_steps] for k in chunks[0][2]}
        alive = first_episode(dones)
        sums = {"reward": rewards, **metrics}
        return {f"episode_{k}": float((v * alive).sum(0).mean()) for k, v in sums.items()}


def export_params(ts: TrainState):
    """(normaliser, policy, value) in Brax's parameter layout, for ``ppo.export_arrays``."""
    return ts.normalizer, ts.policy, ts.value
