"""The BB-α BNN's model: hyperparameters, factorized Gaussian posterior, sampled networks, energy.

After Killian et al. (2017) and Hernández-Lobato et al. (2016); the fit is in ``bnn.py``.

Design notes: docs/design_notes/learn.md#dpt_jaxlearnbnn_modelpy
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpt_jax.validation import check_int, check_range, check_widths

PyTree = Any
LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class BNNConfig:
    """Hyperparameters of the BB-α BNN and its alternating fit (defaults: the HiP-MDP code's)."""

    hidden: tuple[int, ...] = (25, 25)
    """Widths of the ReLU hidden layers."""
    alpha: float = 0.5
    """BB-α divergence parameter in (0, 1]; α → 0 is variational Bayes."""
    num_samples: int = 50
    """K, weight samples per energy evaluation (shared by the minibatch)."""
    learning_rate: float = 2.5e-4
    """Adam learning rate of the posterior (means, rho, log noise variance)."""
    batch_size: int = 32
    """Minibatch size, for the posterior and for each instance's latent."""
    latent_dim: int = 5
    """Dimension of each latent embedding w_n."""
    latent_learning_rate: float = 5e-4
    """Adam learning rate of the latents (training fit and infer_latent)."""
    prior_var: float = 1.0
    """v_prior, variance of the zero-mean Gaussian prior on every weight."""
    init_rho: float = -10.0
    """Initial rho of every weight (v = v_prior * sigmoid(rho))."""
    init_mean_std: float = 0.1
    """Initial weight means are init_mean_std * N(0, 1)."""
    init_latent_std: float = 0.1
    """Initial latents are init_latent_std * N(0, 1)."""
    init_log_noise_var: float = 0.0
    """Initial log of the output noise variance (standardized target units)."""
    posterior_steps: int = 100
    """Posterior minibatch steps per alternation (latents fixed)."""
    latent_steps: int = 50
    """Latent minibatch steps per alternation (posterior fixed), all instances in parallel."""
    num_alternations: int = 60
    """Default number of posterior/latent alternations of a full batch fit."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", check_widths("hidden", self.hidden))
        check_range("alpha", self.alpha, 0.0, 1.0, low_inclusive=False)
        check_int("num_samples", self.num_samples, 1)
        check_range("learning_rate", self.learning_rate, 0.0, low_inclusive=False)
        check_int("batch_size", self.batch_size, 1)
        check_int("latent_dim", self.latent_dim, 1)
        check_range("latent_learning_rate", self.latent_learning_rate, 0.0, low_inclusive=False)
        check_range("prior_var", self.prior_var, 0.0, low_inclusive=False)
        check_range("init_rho", self.init_rho, -50.0, 50.0)
        check_range("init_mean_std", self.init_mean_std, 0.0)
        check_range("init_latent_std", self.init_latent_std, 0.0)
        check_range("init_log_noise_var", self.init_log_noise_var, -20.0, 20.0)
        check_int("posterior_steps", self.posterior_steps, 0)
        check_int("latent_steps", self.latent_steps, 0)
        check_int("num_alternations", self.num_alternations, 1)


@struct.dataclass
class Posterior:
    """Variational parameters: weight means and rhos (same pytree) and the log noise variance."""

    mean: PyTree
    rho: PyTree
    log_noise_var: jax.Array


# --------------------------------------------------------------------------------------------
# network with sampled weights


def layer_sizes(config: BNNConfig, in_dim: int, out_dim: int) -> list[tuple[int, int]]:
    sizes = [in_dim, *config.hidden, out_dim]
    return list(zip(sizes[:-1], sizes[1:], strict=True))


def init_mean(key: jax.Array, config: BNNConfig, in_dim: int, out_dim: int) -> PyTree:
    layers = []
    for k, (i, o) in zip(
        jax.random.split(key, len(config.hidden) + 1),
        layer_sizes(config, in_dim, out_dim),
        strict=True,
    ):
        kw, kb = jax.random.split(k)
        layers.append(
            {
                "w": config.init_mean_std * jax.random.normal(kw, (i, o)),
                "b": config.init_mean_std * jax.random.normal(kb, (o,)),
            }
        )
    return tuple(layers)


def flat(tree: PyTree) -> jax.Array:
    """All leaves of a weight pytree (no sample axis) as one vector ``(D,)``."""
    return jnp.concatenate([x.reshape(-1) for x in jax.tree_util.tree_leaves(tree)])


def unflat_samples(like: PyTree, flat: jax.Array) -> PyTree:
    """Inverse of :func:`flat` for ``(K, D)``: leaves ``(K, *leaf.shape)`` shaped like ``like``."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    cuts = np.cumsum([int(np.prod(x.shape)) for x in leaves])[:-1].tolist()
    parts = jnp.split(flat, cuts, axis=1)
    k = flat.shape[0]
    shaped = [p.reshape((k,) + x.shape) for p, x in zip(parts, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, shaped)


def flat_mean_var(config: BNNConfig, posterior: Posterior) -> tuple[jax.Array, jax.Array]:
    """Flat means ``m`` and variances ``v = v_prior * sigmoid(rho)``, each ``(D,)``."""
    return flat(posterior.mean), config.prior_var * jax.nn.sigmoid(flat(posterior.rho))


def num_weights(posterior: Posterior) -> int:
    """D, the number of network weights and biases."""
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(posterior.mean))


def sample_noise(key: jax.Array, posterior: Posterior, num_samples: int) -> jax.Array:
    """Standard normal ``ε`` of shape ``(num_samples, D)`` (leaf order of ``posterior.mean``)."""
    return jax.random.normal(key, (num_samples, num_weights(posterior)), jnp.float32)


def flat_weights(config: BNNConfig, posterior: Posterior, noise: jax.Array) -> jax.Array:
    """``W_k = m + sqrt(v) ε_k``, shape ``(K, D)``."""
    m, v = flat_mean_var(config, posterior)
    return m + jnp.sqrt(v) * noise


def weights_from_noise(config: BNNConfig, posterior: Posterior, noise: jax.Array) -> PyTree:
    """Sampled networks: the mean pytree's layers with a leading ``K`` axis on every leaf."""
    return unflat_samples(posterior.mean, flat_weights(config, posterior, noise))


def forward(weights: PyTree, x: jax.Array) -> jax.Array:
    """Outputs ``(K, ..., out)`` of K sampled networks (leading axis of ``weights``) on ``x``."""
    lead = x.shape[:-1]
    h = jnp.matmul(x.reshape(-1, x.shape[-1]), weights[0]["w"]) + weights[0]["b"][:, None]
    h = forward_rest(weights[1:], h)
    return h.reshape((h.shape[0],) + lead + (h.shape[-1],))


def forward_rest(layers: PyTree, h: jax.Array) -> jax.Array:
    """The layers after the first, on first-layer pre-activations ``h`` ``(K, M, H)``."""
    for layer in layers:
        h = jnp.matmul(jax.nn.relu(h), layer["w"]) + layer["b"][:, None]
    return h


def log_likelihood(posterior: Posterior, weights: PyTree, x: jax.Array, y: jax.Array) -> jax.Array:
    """``log p(y_n | x_n, W_k)``, shape ``(K, B)``."""
    pred = forward(weights, x)
    lnv = posterior.log_noise_var
    per_dim = -0.5 * (LOG_2PI + lnv) - 0.5 * (y[None] - pred) ** 2 * jnp.exp(-lnv)
    return jnp.sum(per_dim, axis=-1)


def reduced_log_site(
    config: BNNConfig, flat_w: jax.Array, noise: jax.Array, dataset_size: jax.Array
) -> jax.Array:
    """``log f(W_k) - (1/N) Σ m²/(2v)``, shape ``(K,)`` (the k-independent part cancels)."""
    per_k = jnp.sum(-0.5 * noise**2 + flat_w**2 / (2.0 * config.prior_var), axis=-1)
    return per_k / dataset_size


def row_terms(
    config: BNNConfig,
    posterior: Posterior,
    noise: jax.Array,
    x: jax.Array,
    y: jax.Array,
    dataset_size: jax.Array,
) -> jax.Array:
    """Per row ``(1/α)[logsumexp_k α(log p - log f̃_k) - log K]``, shape ``(B,)``."""
    flat_w = flat_weights(config, posterior, noise)
    ll = log_likelihood(posterior, unflat_samples(posterior.mean, flat_w), x, y)
    lf = reduced_log_site(config, flat_w, noise, dataset_size)
    k = ll.shape[0]
    a = config.alpha
    return (jax.nn.logsumexp(a * (ll - lf[:, None]), axis=0) - math.log(k)) / a


def energy(
    config: BNNConfig,
    posterior: Posterior,
    inputs: jax.Array,
    targets: jax.Array,
    mask: jax.Array,
    key: jax.Array,
    dataset_size: jax.Array,
    noise: jax.Array | None = None,
) -> jax.Array:
    """The BB-α energy (the module's design notes) of one minibatch; pure and differentiable.

    ``inputs`` ``(B, in)`` are network inputs, ``targets`` ``(B, out)`` standardized deltas,
    ``mask`` ``(B,)`` marks real rows (|B| = its sum), ``dataset_size`` is N. ``noise`` (the ε of
    the K samples, ``(K, D)``, see :func:`sample_noise`) overrides sampling from ``key`` with
    ``config.num_samples``.
    """
    if noise is None:
        noise = sample_noise(key, posterior, config.num_samples)
    n = jnp.asarray(dataset_size, jnp.float32)
    rows = row_terms(config, posterior, noise, inputs, targets, n)
    mask_f = mask.astype(jnp.float32)
    nb = jnp.sum(mask_f)
    data = n / jnp.maximum(nb, 1.0) * jnp.sum(rows * mask_f)
    m, v = flat_mean_var(config, posterior)
    half_log = jnp.sum(0.5 * (LOG_2PI + jnp.log(v)))
    quad = jnp.sum(m**2 / (2.0 * v))
    log_z_prior = 0.5 * m.shape[0] * (LOG_2PI + math.log(config.prior_var))
    # With |B| > 0 the m²/(2v) of log Z_q is cancelled by the site (module design notes).
    return -half_log + log_z_prior - data - jnp.where(nb > 0, 0.0, quad)


# --------------------------------------------------------------------------------------------
# inputs, init
