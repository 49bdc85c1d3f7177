"""Test-time use of a fitted BNN: inferring a new instance's latent ``w_b`` from a few transitions
(posterior fixed), and predictions.

The model, its energy and its fit are :mod:`dpt_jax.learn.bnn`.

Design notes: docs/design_notes/learn.md#dpt_jaxlearnbnn_inferencepy
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import optax

from dpt_jax.learn.bnn import (
    BNNState,
    make_inputs,
    make_targets,
    standardize_obs,
)
from dpt_jax.learn.bnn_model import (
    LOG_2PI,
    BNNConfig,
    flat_weights,
    forward,
    forward_rest,
    reduced_log_site,
    sample_noise,
    unflat_samples,
    weights_from_noise,
)


# learning_rate is static: a Python float (or None) picks the optimizer, as config does
@functools.partial(
    jax.jit, static_argnames=("config", "num_steps", "num_samples", "learning_rate")
)
def infer_latent(
    key: jax.Array,
    config: BNNConfig,
    state: BNNState,
    obs: jax.Array,
    action: jax.Array,
    next_obs: jax.Array,
    valid: jax.Array,
    w0: jax.Array,
    num_steps: int,
    num_samples: int | None = None,
    candidates: jax.Array | None = None,
    learning_rate: float | None = None,
) -> jax.Array:
    """Fit one ``w_b`` to ``M`` transitions (posterior fixed) by full-batch Adam from ``w0``
    (step size ``learning_rate``, else ``config.latent_learning_rate``).

    ``obs``/``next_obs`` ``(M, d)``, ``action``/``valid`` ``(M,)``: fixed shapes, one compile for
    any number of real rows. ``candidates`` ``(C, latent_dim)`` (e.g. the training latents): start
    from whichever of ``w0`` and them has the lowest objective. ``num_samples``: K, else
    ``config.num_samples``. With no valid row the result is ``w0``. Several instances:
    :func:`infer_latents` (or ``jax.vmap``).
    """
    k = num_samples or config.num_samples
    noise = sample_noise(key, state.posterior, k)
    flat_w = flat_weights(config, state.posterior, noise)
    weights = unflat_samples(state.posterior.mean, flat_w)
    n = jnp.asarray(state.dataset_size, jnp.float32)
    lf = reduced_log_site(config, flat_w, noise, n)
    one_hot = jax.nn.one_hot(action, state.num_actions)
    sa = jnp.concatenate([standardize_obs(state, obs), one_hot], -1)
    y = make_targets(state, obs, next_obs)
    mask = valid.astype(jnp.float32)
    a = config.alpha
    lnv = state.posterior.log_noise_var
    # The samples are fixed, so the (obs, action) part of the first layer is computed once.
    w1 = weights[0]["w"]
    pre = jnp.matmul(sa, w1[:, : sa.shape[-1]]) + weights[0]["b"][:, None]  # (K, M, H)
    w1_latent = w1[:, sa.shape[-1] :]  # (K, latent_dim, H)

    def objective(w):
        h = pre + jnp.einsum("l,klh->kh", w, w1_latent)[:, None, :]
        pred = forward_rest(weights[1:], h)
        ll = jnp.sum(-0.5 * (LOG_2PI + lnv) - 0.5 * (y[None] - pred) ** 2 * jnp.exp(-lnv), -1)
        rows = (jax.nn.logsumexp(a * (ll - lf[:, None]), axis=0) - math.log(k)) / a
        return -jnp.sum(rows * mask)

    opt = optax.adam(config.latent_learning_rate if learning_rate is None else learning_rate)

    def step(carry, _):
        w, opt_state = carry
        g = jax.grad(objective)(w)
        updates, opt_state = opt.update(g, opt_state, w)
        return (optax.apply_updates(w, updates), opt_state), None

    w0 = jnp.asarray(w0, jnp.float32)
    start = w0
    if candidates is not None:
        starts = jnp.concatenate([w0[None], jnp.asarray(candidates, jnp.float32)], axis=0)
        start = starts[jnp.argmin(jax.vmap(objective)(starts))]
    (w, _), _ = jax.lax.scan(step, (start, opt.init(start)), None, length=num_steps)
    return jnp.where(jnp.any(valid), w, w0)


@functools.partial(jax.jit, static_argnames=("config", "num_steps", "num_samples", "batch_size"))
def infer_latents(
    key: jax.Array,
    config: BNNConfig,
    state: BNNState,
    obs: jax.Array,
    action: jax.Array,
    next_obs: jax.Array,
    valid: jax.Array,
    w0: jax.Array,
    num_steps: int,
    num_samples: int | None = None,
    batch_size: int | None = None,
) -> jax.Array:
    """:func:`infer_latent` over a leading instance axis of the data and ``w0`` (own key each).

    ``batch_size=None`` vmaps all instances at once (best on accelerators); an integer runs
    ``lax.map`` over chunks of that many, which keeps activations in cache on CPUs.
    """
    keys = jax.random.split(key, obs.shape[0])

    def one(args):
        kk, o, a, n, v, w = args
        return infer_latent(kk, config, state, o, a, n, v, w, num_steps, num_samples)

    args = (keys, obs, action, next_obs, valid, w0)
    if batch_size is None:
        return jax.vmap(one)(args)
    return jax.lax.map(one, args, batch_size=batch_size)


def predict_delta_samples(
    key: jax.Array,
    config: BNNConfig,
    state: BNNState,
    obs: jax.Array,
    action: jax.Array,
    w: jax.Array,
    num_samples: int | None = None,
) -> jax.Array:
    """State changes ``(K, ..., d)`` in obs units from K sampled networks (leading axes free)."""
    k = config.num_samples if num_samples is None else num_samples
    noise = sample_noise(key, state.posterior, k)
    weights = weights_from_noise(config, state.posterior, noise)
    out = forward(weights, make_inputs(state, obs, action, w))
    return out * state.delta_std + state.delta_mean


def predict(
    key: jax.Array,
    config: BNNConfig,
    state: BNNState,
    obs: jax.Array,
    action: jax.Array,
    w: jax.Array,
    num_samples: int | None = None,
) -> jax.Array:
    """Next observation: ``obs`` + the mean state change over K sampled networks (obs units)."""
    deltas = predict_delta_samples(key, config, state, obs, action, w, num_samples)
    return obs + jnp.mean(deltas, axis=0)
