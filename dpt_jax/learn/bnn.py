"""The BB-α BNN transition model's fit: the data, the state, ``init`` and the alternating ``fit``.

The model (hyperparameters, posterior, sampled networks, energy) is in ``bnn_model.py``.

Design notes: docs/design_notes/learn.md#dpt_jaxlearnbnnpy
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from dpt_jax.envs.core import Trajectory
from dpt_jax.learn.bnn_model import (
    BNNConfig,
    Posterior,
    energy,
    flat_weights,
    forward,
    init_mean,
    num_weights,
    row_terms,
    sample_noise,
    weights_from_noise,
)
from dpt_jax.validation import check_int, check_range

__all__ = [
    "BNNConfig",
    "BNNState",
    "Posterior",
    "TransitionData",
    "energy",
    "fit",
    "flat_weights",
    "forward",
    "init",
    "latent_mean",
    "make_inputs",
    "make_targets",
    "num_weights",
    "sample_noise",
    "weights_from_noise",
]

PyTree = Any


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

        Leaves ``(I, ..., d)`` (``obs``/``next_obs``) and ``(I, ...)`` (``action``/``valid``): the
        axes between the first and the feature axis are flattened, row-major. ``instance_ids``
        (``(I,)`` ints, default ``arange(I)``) labels each leading index. Rows are valid when the
        step was valid and produced no fault.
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



def standardize_obs(state: BNNState, obs: jax.Array) -> jax.Array:
    return (obs - state.obs_mean) / state.obs_std


def make_inputs(state: BNNState, obs: jax.Array, action: jax.Array, w: jax.Array) -> jax.Array:
    """Network input ``[standardized obs, one-hot action, w]`` (leading axes broadcast)."""
    s = standardize_obs(state, obs)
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
    mean = init_mean(k_mean, config, obs_dim + num_actions + config.latent_dim, obs_dim)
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
    std_obs = standardize_obs(state, data.obs)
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
        rows = row_terms(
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
    alt_keys: jax.Array, config: BNNConfig, state: BNNState, data: TransitionData
) -> tuple[BNNState, dict[str, jax.Array]]:
    """Alternate posterior and latent updates once per key of ``alt_keys`` (one jitted scan).

    Returns the new state (its normalization kept) and the history ``energy`` and
    ``latent_objective``, one value per alternation. Compiles once per ``(config, number of keys,
    data shape)``; calls on consecutive slices of one key array equal one call on all of it, so
    callers may chunk (and report progress per chunk).
    """
    if alt_keys.ndim != 1 or alt_keys.shape[0] < 1:
        raise ValueError(f"alt_keys must be a non-empty 1-D key array, got shape {alt_keys.shape}")
    return _fit_jit(alt_keys, config, state, data)
