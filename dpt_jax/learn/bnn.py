"""BB-α Bayesian neural network transition model with per-instance latent embeddings.

The model of Killian et al. (2017) / Hernández-Lobato et al. (2016), as used by HiP-MDP and DPT.

Network: ReLU MLP with a linear output on ``x = [standardized obs, one-hot action, w]``, predicting
the standardized state change ``y = (next_obs - obs - delta_mean) / delta_std``. The weights have a
factorized Gaussian posterior ``q(W) = N(m, v)``, ``v = v_prior * sigmoid(rho)``, prior
``N(0, v_prior)``; the likelihood is Gaussian with one learned scalar noise variance
``exp(log_noise_var)`` shared by the output dimensions. Latents ``w_n`` are point estimates, one per
training instance.

Energy (HIPMDP_FACTS §4) for a minibatch ``B`` of a data set of ``N`` valid rows, with ``K`` weight
samples ``W_k ~ q`` shared by the batch::

    E = -log Z_q + log Z_prior
        - (N/|B|) (1/α) Σ_{n∈B} [logsumexp_k α (log p(y_n | x_n, W_k) - log f(W_k)) - log K]

    log Z_q     = Σ_d ½ log(2π v_d) + m_d² / (2 v_d)
    log Z_prior = (D/2) log(2π v_prior)

``f`` is the tied site whose natural parameters are ``(q - prior)/N`` in the Gaussian sufficient
statistics ``(W, W²)``; with prior mean 0 this gives::

    log f(W) = (1/N) Σ_d [ (m_d / v_d) W_d - (1/(2 v_d) - 1/(2 v_prior)) W_d² ]

With the reparameterization ``W = m + sqrt(v) ε`` this equals
``(1/N) Σ_d [m_d²/(2 v_d) - ε_d²/2 + W_d²/(2 v_prior)]``. The first term does not depend on ``k``,
so it leaves the logsumexp and cancels the ``m²/(2v)`` of ``log Z_q`` exactly; the code evaluates
this algebraically identical form, which avoids cancelling two terms of size ``D m²/(2v)`` (≈1e5 at
``rho = -10``) in float32. As ``α → 0`` the energy tends to the Monte Carlo negative ELBO.

Minibatches are drawn with replacement. Valid rows are sorted (stably) by instance, so each instance
owns a contiguous segment ``[start_n, start_n + count_n)`` of one index table of length N; a
per-instance minibatch is ``table[start_n + randint(0, count_n)]``. No padded per-instance tables or
static maximum counts are needed, so any data set compiles to one shape.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from dpt_jax.envs.core import Trajectory
from dpt_jax.validation import check_int, check_range

PyTree = Any
_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class BNNConfig:
    """Hyperparameters of the BB-α BNN and its alternating fit (defaults: HIPMDP_FACTS §4)."""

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
        if not isinstance(self.hidden, tuple) or len(self.hidden) < 1:
            raise ValueError(f"hidden must be a non-empty tuple of ints >= 1, got {self.hidden!r}")
        for width in self.hidden:
            check_int("hidden", width, 1)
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
class TransitionData:
    """Flat transitions ``(N, ...)``; rows with ``valid=False`` are padding and never count."""

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    instance: jax.Array
    valid: jax.Array

    @classmethod
    def from_trajectory(cls, traj: Trajectory, instance_ids: Any = None) -> TransitionData:
        """Flatten a trajectory whose leading axis indexes instances.

        Leaves of ``traj`` have shape ``(I, ..., d)`` for ``obs``/``next_obs`` and ``(I, ...)`` for
        ``action``/``valid``, e.g. ``(I, episodes, T)`` or ``(I, T)``; every axis between the first
        and the feature axis is flattened, row-major. ``instance_ids`` (``(I,)`` ints, default
        ``arange(I)``) labels each leading index. Rows are valid when the step was valid and
        produced no fault.
        """
        obs = jnp.asarray(traj.obs, jnp.float32)
        lead = obs.shape[0]
        ids = jnp.arange(lead) if instance_ids is None else jnp.asarray(instance_ids)
        if ids.shape != (lead,):
            raise ValueError(f"instance_ids must have shape ({lead},), got {ids.shape}")
        action = jnp.asarray(traj.action)
        inst = jnp.broadcast_to(ids.reshape((lead,) + (1,) * (action.ndim - 1)), action.shape)
        valid = jnp.asarray(traj.valid, bool) & ~jnp.asarray(traj.fault, bool)
        d = obs.shape[-1]
        return cls(
            obs=obs.reshape(-1, d),
            action=action.reshape(-1).astype(jnp.int32),
            next_obs=jnp.asarray(traj.next_obs, jnp.float32).reshape(-1, d),
            instance=inst.reshape(-1).astype(jnp.int32),
            valid=valid.reshape(-1),
        )

    def pad(self, size: int) -> TransitionData:
        """Pad with invalid rows to ``size`` rows (fixed shapes avoid recompiles)."""
        n = self.obs.shape[0]
        if size < n:
            raise ValueError(f"size must be >= {n} (current rows), got {size}")
        extra = size - n
        grow = lambda x: jnp.concatenate([x, jnp.zeros((extra,) + x.shape[1:], x.dtype)])  # noqa: E731
        return jax.tree_util.tree_map(grow, self)

    @property
    def num_valid(self) -> jax.Array:
        """Number of valid rows."""
        return jnp.sum(self.valid.astype(jnp.int32))


@struct.dataclass
class Posterior:
    """Variational parameters: weight means and rhos (same pytree) and the log noise variance."""

    mean: PyTree
    rho: PyTree
    log_noise_var: jax.Array


@struct.dataclass
class BNNState:
    """Everything a fitted BNN needs: posterior, latents, optimizer states, normalization."""

    posterior: Posterior
    latents: jax.Array
    posterior_opt_state: PyTree
    latent_opt_state: PyTree
    obs_mean: jax.Array
    obs_std: jax.Array
    delta_mean: jax.Array
    delta_std: jax.Array
    dataset_size: jax.Array
    """N, the number of valid training rows (enters the tied site f)."""
    num_actions: int = struct.field(pytree_node=False)

    @property
    def num_instances(self) -> int:
        """Number of training instances (rows of ``latents``)."""
        return int(self.latents.shape[0])


def latent_mean(state: BNNState) -> jax.Array:
    """Mean of the training latents, the DPT test phase's starting ``w_b``."""
    return jnp.mean(state.latents, axis=0)


# --------------------------------------------------------------------------------------------
# network with sampled weights


def _layer_sizes(config: BNNConfig, in_dim: int, out_dim: int) -> list[tuple[int, int]]:
    sizes = [in_dim, *config.hidden, out_dim]
    return list(zip(sizes[:-1], sizes[1:], strict=True))


def _init_mean(key: jax.Array, config: BNNConfig, in_dim: int, out_dim: int) -> PyTree:
    layers = []
    for k, (i, o) in zip(
        jax.random.split(key, len(config.hidden) + 1),
        _layer_sizes(config, in_dim, out_dim),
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


def _flat(tree: PyTree) -> jax.Array:
    """All leaves of a weight pytree (no sample axis) as one vector ``(D,)``."""
    return jnp.concatenate([x.reshape(-1) for x in jax.tree_util.tree_leaves(tree)])


def _unflat_samples(like: PyTree, flat: jax.Array) -> PyTree:
    """Inverse of :func:`_flat` for ``(K, D)``: leaves ``(K, *leaf.shape)`` shaped like ``like``."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    cuts = np.cumsum([int(np.prod(x.shape)) for x in leaves])[:-1].tolist()
    parts = jnp.split(flat, cuts, axis=1)
    k = flat.shape[0]
    shaped = [p.reshape((k,) + x.shape) for p, x in zip(parts, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, shaped)


def _flat_mean_var(config: BNNConfig, posterior: Posterior) -> tuple[jax.Array, jax.Array]:
    """Flat means ``m`` and variances ``v = v_prior * sigmoid(rho)``, each ``(D,)``."""
    return _flat(posterior.mean), config.prior_var * jax.nn.sigmoid(_flat(posterior.rho))


def num_weights(posterior: Posterior) -> int:
    """D, the number of network weights and biases."""
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(posterior.mean))


def sample_noise(key: jax.Array, posterior: Posterior, num_samples: int) -> jax.Array:
    """Standard normal ``ε`` of shape ``(num_samples, D)`` (leaf order of ``posterior.mean``)."""
    return jax.random.normal(key, (num_samples, num_weights(posterior)), jnp.float32)


def flat_weights(config: BNNConfig, posterior: Posterior, noise: jax.Array) -> jax.Array:
    """``W_k = m + sqrt(v) ε_k``, shape ``(K, D)``."""
    m, v = _flat_mean_var(config, posterior)
    return m + jnp.sqrt(v) * noise


def weights_from_noise(config: BNNConfig, posterior: Posterior, noise: jax.Array) -> PyTree:
    """Sampled networks: the mean pytree's layers with a leading ``K`` axis on every leaf."""
    return _unflat_samples(posterior.mean, flat_weights(config, posterior, noise))


def forward(weights: PyTree, x: jax.Array) -> jax.Array:
    """Outputs ``(K, ..., out)`` of K sampled networks (leading axis of ``weights``) on ``x``."""
    lead = x.shape[:-1]
    h = jnp.matmul(x.reshape(-1, x.shape[-1]), weights[0]["w"]) + weights[0]["b"][:, None]
    h = _forward_rest(weights[1:], h)
    return h.reshape((h.shape[0],) + lead + (h.shape[-1],))


def _forward_rest(layers: PyTree, h: jax.Array) -> jax.Array:
    """The layers after the first, on first-layer pre-activations ``h`` ``(K, M, H)``."""
    for layer in layers:
        h = jnp.matmul(jax.nn.relu(h), layer["w"]) + layer["b"][:, None]
    return h


def _log_lik(posterior: Posterior, weights: PyTree, x: jax.Array, y: jax.Array) -> jax.Array:
    """``log p(y_n | x_n, W_k)``, shape ``(K, B)``."""
    pred = forward(weights, x)
    lnv = posterior.log_noise_var
    per_dim = -0.5 * (_LOG_2PI + lnv) - 0.5 * (y[None] - pred) ** 2 * jnp.exp(-lnv)
    return jnp.sum(per_dim, axis=-1)


def _reduced_log_site(
    config: BNNConfig, flat_w: jax.Array, noise: jax.Array, dataset_size: jax.Array
) -> jax.Array:
    """``log f(W_k) - (1/N) Σ m²/(2v)``, shape ``(K,)`` (the k-independent part cancels)."""
    per_k = jnp.sum(-0.5 * noise**2 + flat_w**2 / (2.0 * config.prior_var), axis=-1)
    return per_k / dataset_size


def _row_terms(
    config: BNNConfig,
    posterior: Posterior,
    noise: jax.Array,
    x: jax.Array,
    y: jax.Array,
    dataset_size: jax.Array,
) -> jax.Array:
    """Per row ``(1/α)[logsumexp_k α(log p - log f̃_k) - log K]``, shape ``(B,)``."""
    flat_w = flat_weights(config, posterior, noise)
    ll = _log_lik(posterior, _unflat_samples(posterior.mean, flat_w), x, y)
    lf = _reduced_log_site(config, flat_w, noise, dataset_size)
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
    """The BB-α energy (module docstring) of one minibatch; pure and differentiable.

    ``inputs`` ``(B, in)`` are network inputs, ``targets`` ``(B, out)`` standardized deltas,
    ``mask`` ``(B,)`` marks real rows (|B| = its sum), ``dataset_size`` is N. ``noise`` (the ε of
    the K samples, ``(K, D)``, see :func:`sample_noise`) overrides sampling from ``key`` with
    ``config.num_samples``.
    """
    if noise is None:
        noise = sample_noise(key, posterior, config.num_samples)
    n = jnp.asarray(dataset_size, jnp.float32)
    rows = _row_terms(config, posterior, noise, inputs, targets, n)
    mask_f = mask.astype(jnp.float32)
    nb = jnp.sum(mask_f)
    data = n / jnp.maximum(nb, 1.0) * jnp.sum(rows * mask_f)
    m, v = _flat_mean_var(config, posterior)
    half_log = jnp.sum(0.5 * (_LOG_2PI + jnp.log(v)))
    quad = jnp.sum(m**2 / (2.0 * v))
    log_z_prior = 0.5 * m.shape[0] * (_LOG_2PI + math.log(config.prior_var))
    # With |B| > 0 the m²/(2v) of log Z_q is cancelled by the site (module docstring).
    return -half_log + log_z_prior - data - jnp.where(nb > 0, 0.0, quad)


# --------------------------------------------------------------------------------------------
# inputs, init


def _std_obs(state: BNNState, obs: jax.Array) -> jax.Array:
    return (obs - state.obs_mean) / state.obs_std


def make_inputs(state: BNNState, obs: jax.Array, action: jax.Array, w: jax.Array) -> jax.Array:
    """Network input ``[standardized obs, one-hot action, w]`` (leading axes broadcast)."""
    s = _std_obs(state, obs)
    a = jax.nn.one_hot(action, state.num_actions, dtype=s.dtype)
    w = jnp.broadcast_to(w, s.shape[:-1] + w.shape[-1:])
    return jnp.concatenate([s, a, w], axis=-1)


def make_targets(state: BNNState, obs: jax.Array, next_obs: jax.Array) -> jax.Array:
    """Standardized state change ``(next_obs - obs - delta_mean) / delta_std``."""
    return (next_obs - obs - state.delta_mean) / state.delta_std


def _optimizers(config: BNNConfig):
    # optax.flatten: one fused Adam update over all leaves (much less to compile).
    return optax.flatten(optax.adam(config.learning_rate)), optax.adam(config.latent_learning_rate)


def _masked_moments(x: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    w = valid.astype(jnp.float32)[:, None]
    count = jnp.maximum(jnp.sum(w), 1.0)
    mean = jnp.sum(x * w, axis=0) / count
    std = jnp.sqrt(jnp.sum((x - mean) ** 2 * w, axis=0) / count)
    return mean, jnp.where(std > 1e-6, std, 1.0)


def init(
    key: jax.Array, config: BNNConfig, data: TransitionData, num_actions: int, num_instances: int
) -> BNNState:
    """Fresh state: weights, latents, optimizers, normalization from the valid rows of ``data``."""
    check_int("num_actions", num_actions, 1)
    check_int("num_instances", num_instances, 1)
    if data.obs.ndim != 2 or data.next_obs.shape != data.obs.shape:
        raise ValueError(
            f"data.obs and data.next_obs must be (N, d), got {data.obs.shape} "
            f"and {data.next_obs.shape}"
        )
    valid = np.asarray(data.valid, bool)
    if not valid.any():
        raise ValueError("data must contain at least one valid row")
    check_range("data.action", np.asarray(data.action)[valid], 0, num_actions - 1)
    check_range("data.instance", np.asarray(data.instance)[valid], 0, num_instances - 1)
    return _init_jit(key, config, data, num_actions, num_instances)


@functools.partial(jax.jit, static_argnames=("config", "num_actions", "num_instances"))
def _init_jit(
    key: jax.Array, config: BNNConfig, data: TransitionData, num_actions: int, num_instances: int
) -> BNNState:
    obs_dim = data.obs.shape[1]
    obs_mean, obs_std = _masked_moments(data.obs, data.valid)
    delta_mean, delta_std = _masked_moments(data.next_obs - data.obs, data.valid)
    k_mean, k_lat = jax.random.split(key)
    mean = _init_mean(k_mean, config, obs_dim + num_actions + config.latent_dim, obs_dim)
    posterior = Posterior(
        mean=mean,
        rho=jax.tree_util.tree_map(lambda m: jnp.full_like(m, config.init_rho), mean),
        log_noise_var=jnp.asarray(config.init_log_noise_var, jnp.float32),
    )
    latents = config.init_latent_std * jax.random.normal(k_lat, (num_instances, config.latent_dim))
    opt_post, opt_lat = _optimizers(config)
    return BNNState(
        posterior=posterior,
        latents=latents,
        posterior_opt_state=opt_post.init(posterior),
        latent_opt_state=opt_lat.init(latents),
        obs_mean=obs_mean,
        obs_std=obs_std,
        delta_mean=delta_mean,
        delta_std=delta_std,
        dataset_size=data.num_valid,
        num_actions=num_actions,
    )


# --------------------------------------------------------------------------------------------
# fit


def _index_table(data: TransitionData, num_instances: int):
    """Valid rows sorted by instance (invalid last) and each instance's (start, count)."""
    label = jnp.where(data.valid, data.instance, num_instances)
    table = jnp.argsort(label, stable=True)
    counts = jnp.zeros(num_instances + 1, jnp.int32).at[label].add(1)[:num_instances]
    starts = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(counts)[:-1]])
    return table, starts, counts


def _fit_impl(
    alt_keys: jax.Array, config: BNNConfig, state: BNNState, data: TransitionData
):
    num_inst = state.num_instances
    opt_post, opt_lat = _optimizers(config)
    std_obs = _std_obs(state, data.obs)
    sa = jnp.concatenate([std_obs, jax.nn.one_hot(data.action, state.num_actions)], axis=-1)
    y_all = make_targets(state, data.obs, data.next_obs)
    table, starts, counts = _index_table(data, num_inst)
    n_valid = jnp.sum(counts)
    n_f = n_valid.astype(jnp.float32)
    bs = config.batch_size

    def gather(idx, latents):
        x = jnp.concatenate([sa[idx], latents[data.instance[idx]]], axis=-1)
        return x, y_all[idx]

    def post_step(carry, step_key):
        posterior, opt_state, latents = carry
        k_idx, k_e = jax.random.split(step_key)
        idx = table[jax.random.randint(k_idx, (bs,), 0, jnp.maximum(n_valid, 1))]
        x, y = gather(idx, latents)
        mask = jnp.broadcast_to(n_valid > 0, (bs,))
        e, g = jax.value_and_grad(energy, argnums=1)(config, posterior, x, y, mask, k_e, n_f)
        updates, opt_state = opt_post.update(g, opt_state, posterior)
        return (optax.apply_updates(posterior, updates), opt_state, latents), e

    def latent_objective(latents, posterior, step_key):
        # Each instance's minibatch comes from its own segment of the table; the K weight
        # samples are shared by all instances' rows (as by a minibatch), one big matmul.
        k_idx, k_e = jax.random.split(step_key)
        offsets = jax.random.randint(k_idx, (num_inst, bs), 0, jnp.maximum(counts, 1)[:, None])
        idx = table[starts[:, None] + offsets]  # (I, bs)
        x = jnp.concatenate(
            [sa[idx], jnp.broadcast_to(latents[:, None, :], (num_inst, bs, latents.shape[1]))], -1
        )
        noise = sample_noise(k_e, posterior, config.num_samples)
        rows = _row_terms(
            config,
            posterior,
            noise,
            x.reshape(num_inst * bs, -1),
            y_all[idx].reshape(num_inst * bs, -1),
            n_f,
        ).reshape(num_inst, bs)
        # Instance n's share of the data term of the full-data energy (N_n / |B_n| scaling).
        per_instance = -(counts.astype(jnp.float32) / bs) * jnp.sum(rows, axis=1) * (counts > 0)
        return jnp.sum(per_instance)

    def lat_step(carry, step_key):
        posterior, opt_state, latents = carry
        e, g = jax.value_and_grad(latent_objective)(latents, posterior, step_key)
        updates, opt_state = opt_lat.update(g, opt_state, latents)
        return (posterior, opt_state, optax.apply_updates(latents, updates)), e

    def alternation(carry, alt_key):
        posterior, post_opt, lat_opt, latents = carry
        k_post, k_lat = jax.random.split(alt_key)
        (posterior, post_opt, _), e_post = jax.lax.scan(
            post_step,
            (posterior, post_opt, latents),
            jax.random.split(k_post, config.posterior_steps),
        )
        (_, lat_opt, latents), e_lat = jax.lax.scan(
            lat_step, (posterior, lat_opt, latents), jax.random.split(k_lat, config.latent_steps)
        )
        mean_or_nan = lambda e: jnp.mean(e) if e.shape[0] else jnp.nan  # noqa: E731
        return (posterior, post_opt, lat_opt, latents), (mean_or_nan(e_post), mean_or_nan(e_lat))

    carry0 = (state.posterior, state.posterior_opt_state, state.latent_opt_state, state.latents)
    (posterior, post_opt, lat_opt, latents), (e_post, e_lat) = jax.lax.scan(
        alternation, carry0, alt_keys
    )
    new_state = state.replace(
        posterior=posterior,
        posterior_opt_state=post_opt,
        latent_opt_state=lat_opt,
        latents=latents,
        dataset_size=n_valid,
    )
    return new_state, {"energy": e_post, "latent_objective": e_lat}


_fit_jit = jax.jit(_fit_impl, static_argnames=("config",))


def fit(
    key: jax.Array, config: BNNConfig, state: BNNState, data: TransitionData, num_alternations: int
) -> tuple[BNNState, dict[str, jax.Array]]:
    """Alternate posterior and latent updates ``num_alternations`` times (one jitted scan).

    Each alternation runs ``config.posterior_steps`` minibatch steps on all valid rows (latents
    fixed), then ``config.latent_steps`` steps on every ``w_n`` in parallel, each on minibatches of
    its own instance's rows (posterior fixed). The normalization of ``state`` is kept. History:
    ``energy`` (mean posterior-step energy) and ``latent_objective`` (mean over latent steps of the
    summed per-instance data terms), one value per alternation. Compiles once per
    ``(config, num_alternations, data shape)``, so callers may chunk.
    """
    check_int("num_alternations", num_alternations, 1)
    return _fit_jit(jax.random.split(key, num_alternations), config, state, data)


def fit_alternations(
    alt_keys: jax.Array, config: BNNConfig, state: BNNState, data: TransitionData
) -> tuple[BNNState, dict[str, jax.Array]]:
    """:func:`fit` with one given key per alternation: ``fit(key, ..., n)`` equals calls of this
    on consecutive slices of ``jax.random.split(key, n)`` (callers report progress per slice)."""
    if alt_keys.ndim != 1 or alt_keys.shape[0] < 1:
        raise ValueError(f"alt_keys must be a non-empty 1-D key array, got shape {alt_keys.shape}")
    return _fit_jit(alt_keys, config, state, data)
