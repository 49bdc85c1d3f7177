"""The PCA embedding baseline of DPT: w_PCA from the mean state change after each action.

Sign convention (SVD signs are arbitrary): each component is flipped so that its entry of largest
absolute value is positive (the first such entry on ties).

Design notes: docs/design_notes/learn.md#dpt_jaxlearnpcapy
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from dpt_jax.validation import check_int


@struct.dataclass
class TransitionSums:
    """Running sums of state changes, from which :func:`features_from_sums` gives psi: sums add
    over chunks of transitions, so psi of a long batch needs no copy of the batch."""

    counts: jax.Array
    """(A,) valid rows per action."""
    sums: jax.Array
    """(A, d) summed ``next_obs - obs`` per action."""
    total: jax.Array
    """() valid rows."""
    overall: jax.Array
    """(d,) summed ``next_obs - obs`` over all valid rows."""

    def __add__(self, other: TransitionSums) -> TransitionSums:
        return jax.tree_util.tree_map(jnp.add, self, other)


def transition_sums(
    obs: jax.Array, action: jax.Array, next_obs: jax.Array, valid: jax.Array, num_actions: int
) -> TransitionSums:
    """The :class:`TransitionSums` of the valid rows (any leading shape, flattened)."""
    obs = jnp.asarray(obs, jnp.float32)
    d = obs.shape[-1]
    delta = (jnp.asarray(next_obs, jnp.float32) - obs).reshape(-1, d)
    mask = jnp.asarray(valid, bool).reshape(-1).astype(jnp.float32)
    onehot = jax.nn.one_hot(jnp.asarray(action).reshape(-1), num_actions, dtype=jnp.float32)
    weights = onehot * mask[:, None]  # (N, A)
    return TransitionSums(
        counts=weights.sum(0), sums=weights.T @ delta, total=mask.sum(), overall=mask @ delta
    )


def features_from_sums(s: TransitionSums) -> jax.Array:
    """psi from :class:`TransitionSums` (see :func:`transition_features`)."""
    num_actions, d = s.sums.shape
    overall = jnp.where(s.total > 0, s.overall / jnp.maximum(s.total, 1.0), 0.0)  # (d,)
    per_action = s.sums / jnp.maximum(s.counts, 1.0)[:, None]
    psi = jnp.where((s.counts > 0)[:, None], per_action, overall[None, :])
    return psi.reshape(num_actions * d)


@functools.partial(jax.jit, static_argnames=("num_actions",))
def transition_features(
    obs: jax.Array,
    action: jax.Array,
    next_obs: jax.Array,
    valid: jax.Array,
    num_actions: int,
) -> jax.Array:
    """psi: the mean state change after each action, concatenated over actions.

    ``obs``/``next_obs`` (..., d), ``action``/``valid`` (...): any leading shape, flattened. Returns
    ``(num_actions * d,)`` float32, block ``psi[a*d:(a+1)*d]`` the mean of ``next_obs - obs`` over
    valid rows with action ``a`` (no such row: over all valid rows; no valid row: zeros).
    """
    return features_from_sums(transition_sums(obs, action, next_obs, valid, num_actions))


@struct.dataclass
class PCAEmbedding:
    """A fitted PCA basis: ``w = (psi - mean) @ components``."""

    mean: jax.Array
    """(D,) mean of the training psi (zeros when fitted uncentred)."""
    components: jax.Array
    """(D, k) orthonormal principal directions V, signs as in the module docstring."""
    singular_values: jax.Array
    """(k,) singular values of the (centred) training matrix, descending."""


def fit_pca(psi_matrix: jax.Array, k: int, *, center: bool = True) -> PCAEmbedding:
    """Top-``k`` principal directions of ``psi_matrix`` (n instances, D features).

    ``k`` must be an integer in ``[1, min(n, D)]``. Centred across instances unless ``center`` is
    False.
    """
    psi_matrix = jnp.asarray(psi_matrix, jnp.float32)
    if psi_matrix.ndim != 2:
        raise ValueError(f"psi_matrix must have shape (n, D), got {psi_matrix.shape}")
    n, dim = psi_matrix.shape
    check_int("k", k, 1, min(n, dim))
    return _fit_pca(psi_matrix, k, center)


@functools.partial(jax.jit, static_argnames=("k", "center"))
def _fit_pca(psi_matrix: jax.Array, k: int, center: bool) -> PCAEmbedding:
    mean = psi_matrix.mean(0) if center else jnp.zeros(psi_matrix.shape[1], jnp.float32)
    _, s, vt = jnp.linalg.svd(psi_matrix - mean, full_matrices=False)
    v = vt[:k].T  # (D, k)
    pivot = jnp.argmax(jnp.abs(v), axis=0)
    sign = jnp.where(v[pivot, jnp.arange(k)] < 0, -1.0, 1.0)
    return PCAEmbedding(mean=mean, components=v * sign, singular_values=s[:k])


def project(emb: PCAEmbedding, psi: jax.Array) -> jax.Array:
    """The embedding ``(psi - mean) @ V``: (..., D) -> (..., k)."""
    return (jnp.asarray(psi, jnp.float32) - emb.mean) @ emb.components
