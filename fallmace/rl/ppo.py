"""PPO on the fall environment with Brax's implementation (``brax.training.agents.ppo``), and its policy's export.

Brax 0.14.2 calls ``jax.device_put_replicated``, which JAX 0.10 removed;
``brax_compat`` supplies it for the duration of a call (the copies stacked on a
new leading axis and put on the devices, the layout ``pmap`` reads) and restores
``jax`` afterwards. Everything else is Brax's PPO as published.

The exported policy (``export``) is numpy-only: the observation normaliser's mean
and std and the policy MLP's layers, read by ``fallmace.deploy.joint_policy``.
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np

from fallmace.rl.config import PPOConfig


def _device_put_replicated(x, devices):
    """``jax.device_put_replicated`` as JAX < 0.10 had it: ``x`` copied onto each device along a new axis 0."""
    devices = list(devices)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("d",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


@contextlib.contextmanager
def brax_compat():
    """Give ``jax`` the ``device_put_replicated`` that Brax 0.14.2's trainers call, only while inside."""
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def network_factory(cfg: PPOConfig):
    """Brax's PPO networks at the config's sizes (tanh-squashed Gaussian policy, swish MLPs)."""
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=tuple(cfg.policy_hidden),
                             value_hidden_layer_sizes=tuple(cfg.value_hidden))


def make_networks(env, cfg: PPOConfig):
    """Brax's PPO networks for ``env`` at ``cfg``'s sizes, with the observation normaliser ``ppo.train`` uses."""
    from brax.training.acme import running_statistics

    return network_factory(cfg)(env.observation_size, env.action_size,
                                preprocess_observations_fn=running_statistics.normalize)


def init_params(env, cfg: PPOConfig, key):
    """Fresh parameters (normaliser, policy, value) in ``ppo.train``'s layout, built without the environment (the
    template a checkpoint restores into)."""
    from brax.training.acme import running_statistics

    nets = make_networks(env, cfg)
    k1, k2 = jax.random.split(key)
    norm = running_statistics.init_state(jax.ShapeDtypeStruct((env.observation_size,), jnp.float32))
    return norm, nets.policy_network.init(k1), nets.value_network.init(k2)


def train(env, cfg: PPOConfig, progress_fn=None, params_fn=None, restore_params=None):
    """Brax's ``ppo.train`` on ``env`` with ``cfg``: (make_policy, params (normaliser, policy, value), metrics).
    ``progress_fn(step, metrics)`` is called at each evaluation, ``params_fn(step, make_policy, params)`` too."""
    from brax.training.agents.ppo import train as ppo

    kw = {}
    if progress_fn is not None:
        kw["progress_fn"] = progress_fn
    if params_fn is not None:
        kw["policy_params_fn"] = params_fn
    with brax_compat():
        return ppo.train(environment=env, num_timesteps=cfg.num_timesteps, episode_length=env.episode_steps,
                         num_envs=cfg.num_envs, unroll_length=cfg.unroll_length, batch_size=cfg.batch_size,
                         num_minibatches=cfg.num_minibatches, num_updates_per_batch=cfg.num_updates_per_batch,
                         learning_rate=cfg.learning_rate, entropy_cost=cfg.entropy_cost, discounting=cfg.discounting,
                         clipping_epsilon=cfg.clipping_epsilon, gae_lambda=cfg.gae_lambda,
                         max_grad_norm=cfg.max_grad_norm,
                         reward_scaling=cfg.reward_scaling, normalize_observations=True, num_evals=cfg.num_evals,
                         num_eval_envs=cfg.num_eval_envs, deterministic_eval=True, seed=cfg.seed,
                         network_factory=network_factory(cfg), restore_params=restore_params, **kw)


def layer_names(layers) -> list[str]:
    """The ``hidden_<i>`` layer names of an MLP's parameters, in layer order."""
    return sorted((k for k in layers if k.startswith("hidden_")), key=lambda k: int(k.split("_")[1]))


def export_arrays(params) -> dict[str, np.ndarray]:
    """The deterministic policy as numpy arrays: ``obs_mean``, ``obs_std`` and per layer ``w{i}``, ``b{i}``
    (the last layer's first ``action_size`` outputs are the Gaussian's mean, squashed by tanh)."""
    normalizer, policy = params[0], params[1]
    layers = policy["params"]
    names = layer_names(layers)
    out = {"obs_mean": np.asarray(normalizer.mean, np.float32), "obs_std": np.asarray(normalizer.std, np.float32)}
    for i, name in enumerate(names):
        out[f"w{i}"] = np.asarray(layers[name]["kernel"], np.float32)
        out[f"b{i}"] = np.asarray(layers[name]["bias"], np.float32)
    return out
