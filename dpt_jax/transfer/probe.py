"""A probe at the start of a new instance's first episode: an option of DPT and DPT-BPR
(``eval.probe_steps``), after SEPT (Yang et al. 2020), which probes the same HIV simulator.

For its first ``K`` decisions the agent follows a fixed plan that best tells apart the training
instances whose best policies differ, then acts as its method does on what the plan showed (the
probe's transitions are in the method's seen buffer; its rewards count in the return). The plan
is chosen from the batch alone, at the episode's first observation, among :func:`plans`: for each
plan, the BNN simulates its ``K`` transitions on every training instance ``i``
(``eval.probe_simulations`` sampled networks each, with the model's noise), DPT-BPR's choice
(:func:`dpt_jax.transfer.reuse.choose`) is made from each simulation's likelihoods at the
training latents, and the plan's value is the mean score ``S[i, choice]`` of those choices.
Plans that separate instances with the same best candidate gain nothing, so this is an
information criterion weighted by the reuse stage's performance matrix ``S``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dpt_jax.learn import bnn, bnn_inference
from dpt_jax.transfer import reuse


def plans(num_actions: int, steps: int) -> jax.Array:
    """``(A * A, steps)`` candidate plans: action ``a`` for the first half (rounded down), then
    ``b`` for the rest, over every ordered pair (``a = b``: one action held throughout)."""
    a, b = jnp.meshgrid(jnp.arange(num_actions), jnp.arange(num_actions), indexing="ij")
    first = steps // 2
    head = jnp.repeat(a.reshape(-1, 1), first, axis=1)
    tail = jnp.repeat(b.reshape(-1, 1), steps - first, axis=1)
    return jnp.concatenate([head, tail], axis=1).astype(jnp.int32)


def simulate(
    key: jax.Array, config: bnn.BNNConfig, state: bnn.BNNState, obs0: jax.Array,
    plan: jax.Array, w: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """``(obs, next_obs)``, each ``(K, d)``: ``plan``'s transitions from ``obs0`` under one
    sampled network of the BNN at latent ``w``, with the model's Gaussian noise."""
    net_key, noise_key = jax.random.split(key)
    weights = bnn.weights_from_noise(config, state.posterior, bnn.sample_noise(
        net_key, state.posterior, 1))
    noise_std = jnp.exp(0.5 * state.posterior.log_noise_var)

    def step(obs, inputs):
        action, k = inputs
        out = bnn.forward(weights, bnn.make_inputs(state, obs, action, w))[0]
        eps = noise_std * jax.random.normal(k, out.shape)
        next_obs = obs + (out + eps) * state.delta_std + state.delta_mean
        return next_obs, (obs, next_obs)

    keys = jax.random.split(noise_key, plan.shape[0])
    _, (obs, next_obs) = jax.lax.scan(step, jnp.asarray(obs0, jnp.float32), (plan, keys))
    return obs, next_obs


def plan_values(
    key: jax.Array, config: bnn.BNNConfig, state: bnn.BNNState, scores: jax.Array,
    obs0: jax.Array, candidates: jax.Array, num_simulations: int, num_samples: int | None,
) -> jax.Array:
    """``(P,)``: each plan's mean score of DPT-BPR's choice after it, over the training
    instances and ``num_simulations`` simulations each (the same simulation and likelihood keys
    for every plan: common random numbers)."""
    latents = state.latents
    n = latents.shape[0]
    sim_key, lik_key = jax.random.split(key)
    sim_keys = jax.random.split(sim_key, (n, num_simulations))
    valid = jnp.ones((candidates.shape[1],), bool)

    def value(plan, i, k):
        obs, next_obs = simulate(k, config, state, obs0, plan, latents[i])
        log_lik = bnn_inference.latent_log_likelihoods(
            lik_key, config, state, obs, plan, next_obs, valid, latents, num_samples
        )
        return scores[i, reuse.choose(log_lik, scores)]

    per_sim = jax.vmap(value, in_axes=(None, None, 0))
    per_instance = jax.vmap(per_sim, in_axes=(None, 0, 0))
    per_plan = jax.vmap(lambda p: jnp.mean(per_instance(p, jnp.arange(n), sim_keys)))
    return per_plan(candidates)


def choose_plan(
    key: jax.Array, config: bnn.BNNConfig, state: bnn.BNNState, scores: jax.Array,
    obs0: jax.Array, num_actions: int, steps: int, num_simulations: int,
    num_samples: int | None,
) -> jax.Array:
    """``(steps,)`` actions: the plan of :func:`plans` with the highest :func:`plan_values`."""
    candidates = plans(num_actions, steps)
    values = plan_values(key, config, state, scores, obs0, candidates, num_simulations,
                         num_samples)  # fmt: skip
    return candidates[jnp.argmax(values)]
