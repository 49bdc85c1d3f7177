"""The distilled policy pi(s, w; Y): an MLP classifier from (state, latent) to the expert's action.

Inputs are standardized inside the state, so callers pass raw observations and latents.

Design notes: docs/design_notes/learn.md#dpt_jaxlearnpolicypy
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from dpt_jax.validation import check_int, check_range, check_widths

_STD_FLOOR = 1e-6


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Hyperparameters of the distilled policy and its cross-entropy fit."""

    hidden: tuple[int, ...] = (32,)
    """Widths of the ReLU hidden layers (DPT: one layer of 32)."""
    learning_rate: float = 1e-3
    """Adam step size, in (0, 1]."""
    batch_size: int = 256
    """Rows per minibatch, >= 1 (sampled uniformly with replacement from the valid rows)."""
    num_steps: int = 5000
    """Default number of gradient steps of :func:`fit` and :func:`train`, >= 1."""
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW) when > 0; plain Adam when 0. In [0, 1]."""
    latent_noise: float = 0.0
    """Std of Gaussian noise on the standardized latent inputs of each minibatch, in [0, 10]."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", check_widths("hidden", self.hidden))
        check_range("learning_rate", self.learning_rate, 0.0, 1.0, low_inclusive=False)
        check_int("batch_size", self.batch_size, 1)
        check_int("num_steps", self.num_steps, 1)
        check_range("weight_decay", self.weight_decay, 0.0, 1.0)
        check_range("latent_noise", self.latent_noise, 0.0, 10.0)


class _MLP(nn.Module):
    hidden: tuple[int, ...]
    num_actions: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.num_actions)(x)


@struct.dataclass
class PolicyState:
    """Network parameters, optimizer state and the input standardization of pi(s, w)."""

    params: dict
    opt_state: optax.OptState
    input_mean: jax.Array
    input_std: jax.Array
    latent_mask: jax.Array
    """1.0 on the input columns that are latents (where ``latent_noise`` applies), else 0.0."""
    hidden: tuple[int, ...] = struct.field(pytree_node=False)
    num_actions: int = struct.field(pytree_node=False)


def _optimizer(config: PolicyConfig) -> optax.GradientTransformation:
    if config.weight_decay > 0:
        return optax.adamw(config.learning_rate, weight_decay=config.weight_decay)
    return optax.adam(config.learning_rate)


def init(
    key: jax.Array,
    config: PolicyConfig,
    inputs: jax.Array,
    num_actions: int,
    valid: jax.Array | None = None,
    latent_dim: int = 0,
) -> PolicyState:
    """A fresh policy for ``inputs`` of shape ``(N, d)`` (rows ``[s, w]``) and ``num_actions``.

    The standardization uses the rows with ``valid`` (all rows when omitted); a feature whose std is
    below 1e-6 (e.g. a latent that is constant in the data) is only centred. The last
    ``latent_dim`` columns are the latent ``w`` (they get ``config.latent_noise`` in :func:`fit`).
    """
    check_int("num_actions", num_actions, 1)
    inputs = jnp.asarray(inputs, jnp.float32)
    if inputs.ndim != 2:
        raise ValueError(f"inputs must have shape (N, d), got {inputs.shape}")
    weights = (
        jnp.ones(inputs.shape[0], jnp.float32) if valid is None else jnp.asarray(valid, jnp.float32)
    )
    total = jnp.maximum(weights.sum(), 1.0)
    mean = (weights[:, None] * inputs).sum(0) / total
    var = (weights[:, None] * (inputs - mean) ** 2).sum(0) / total
    std = jnp.sqrt(var)
    std = jnp.where(std < _STD_FLOOR, 1.0, std)
    check_int("latent_dim", latent_dim, 0)
    if latent_dim > inputs.shape[1]:
        raise ValueError(f"latent_dim must be <= {inputs.shape[1]} (input width), got {latent_dim}")
    mask = (jnp.arange(inputs.shape[1]) >= inputs.shape[1] - latent_dim).astype(jnp.float32)
    net = _MLP(tuple(config.hidden), num_actions)
    params = net.init(key, jnp.zeros((1, inputs.shape[1]), jnp.float32))
    return PolicyState(
        params=params,
        opt_state=_optimizer(config).init(params),
        input_mean=mean,
        input_std=std,
        latent_mask=mask,
        hidden=tuple(config.hidden),
        num_actions=num_actions,
    )


def apply(state: PolicyState, inputs: jax.Array) -> jax.Array:
    """Logits for raw concatenated inputs ``[s, w]`` of shape ``(..., d)`` -> ``(..., A)``."""
    x = (jnp.asarray(inputs, jnp.float32) - state.input_mean) / state.input_std
    return _MLP(state.hidden, state.num_actions).apply(state.params, x)


def logits(state: PolicyState, obs: jax.Array, w: jax.Array) -> jax.Array:
    """Logits of pi(s, w); ``w`` broadcasts over the leading axes of ``obs``."""
    obs = jnp.asarray(obs, jnp.float32)
    w = jnp.asarray(w, jnp.float32)
    w = jnp.broadcast_to(w, obs.shape[:-1] + w.shape[-1:])
    return apply(state, jnp.concatenate([obs, w], axis=-1))


def act(state: PolicyState, obs: jax.Array, w: jax.Array) -> jax.Array:
    """Greedy action ``argmax_a pi(s, w)[a]`` (int32); pure, so it vmaps over obs and instances."""
    return jnp.argmax(logits(state, obs, w), axis=-1).astype(jnp.int32)


def ensemble_act(members: PolicyState, obs: jax.Array, w: jax.Array) -> jax.Array:
    """Greedy action (int32) of the mean over ``members`` (states stacked along a leading axis by
    :func:`~dpt_jax.envs.core.stack_trees`) of log pi(a | s, w); one member: :func:`act`."""
    log_probs = jax.vmap(lambda m: jax.nn.log_softmax(logits(m, obs, w), axis=-1))(members)
    return jnp.argmax(jnp.mean(log_probs, axis=0), axis=-1).astype(jnp.int32)


def _fit_impl(
    key: jax.Array,
    config: PolicyConfig,
    state: PolicyState,
    inputs: jax.Array,
    actions: jax.Array,
    valid: jax.Array,
    num_steps: int,
) -> tuple[PolicyState, jax.Array]:
    optimizer = _optimizer(config)
    inputs = inputs.astype(jnp.float32)
    actions = actions.astype(jnp.int32)
    valid = valid.astype(bool)
    n_rows = inputs.shape[0]
    # Indices of the valid rows first; sampling below only draws among them.
    valid_idx = jnp.nonzero(valid, size=n_rows, fill_value=0)[0]
    n_valid = valid.sum()

    def loss_fn(params, x, y, w, noise):
        x = (x - state.input_mean) / state.input_std
        x = x + config.latent_noise * state.latent_mask * noise
        out = _MLP(state.hidden, state.num_actions).apply(params, x)
        ce = optax.softmax_cross_entropy_with_integer_labels(out, y)
        return jnp.sum(ce * w) / jnp.maximum(jnp.sum(w), 1.0)

    def body(carry, step_key):
        params, opt_state = carry
        pick_key, noise_key = jax.random.split(step_key)
        pick = jax.random.randint(pick_key, (config.batch_size,), 0, jnp.maximum(n_valid, 1))
        rows = valid_idx[pick]
        weight = valid[rows].astype(jnp.float32)  # all ones unless there is no valid row at all
        noise = jnp.zeros((config.batch_size, inputs.shape[1]), jnp.float32)
        if config.latent_noise > 0:  # static: no draw when jitter is off
            noise = jax.random.normal(noise_key, noise.shape, jnp.float32)
        loss, grads = jax.value_and_grad(loss_fn)(
            params, inputs[rows], actions[rows], weight, noise
        )
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    (params, opt_state), losses = jax.lax.scan(
        body, (state.params, state.opt_state), jax.random.split(key, num_steps)
    )
    return state.replace(params=params, opt_state=opt_state), losses


_fit_jit = jax.jit(_fit_impl, static_argnames=("config", "num_steps"))


def fit(
    key: jax.Array,
    config: PolicyConfig,
    state: PolicyState,
    inputs: jax.Array,
    actions: jax.Array,
    valid: jax.Array,
    num_steps: int | None = None,
) -> tuple[PolicyState, jax.Array]:
    """``num_steps`` (default ``config.num_steps``) minibatch cross-entropy steps.

    ``inputs`` (N, d) raw ``[s, w]`` rows, ``actions`` (N,) integer targets, ``valid`` (N,) mask.
    Returns the new state and the per-step minibatch losses ``(num_steps,)``. Call repeatedly with
    fresh keys to train in chunks; a chunk size and data shape compile once.
    """
    steps = config.num_steps if num_steps is None else num_steps
    check_int("num_steps", steps, 1)
    inputs = jnp.asarray(inputs)
    if inputs.ndim != 2 or inputs.shape[1] != state.input_mean.shape[0]:
        raise ValueError(
            f"inputs must have shape (N, {state.input_mean.shape[0]}), got {inputs.shape}"
        )
    n_rows = inputs.shape[0]
    for name, arr in (("actions", actions), ("valid", valid)):
        if jnp.shape(arr) != (n_rows,):
            raise ValueError(f"{name} must have shape ({n_rows},), got {jnp.shape(arr)}")
    return _fit_jit(key, config, state, inputs, jnp.asarray(actions), jnp.asarray(valid), steps)


def train(
    key: jax.Array,
    config: PolicyConfig,
    inputs: jax.Array,
    actions: jax.Array,
    valid: jax.Array,
    num_actions: int,
    chunk_size: int | None = None,
) -> tuple[PolicyState, jax.Array]:
    """:func:`init` then ``config.num_steps`` steps of :func:`fit` in chunks of ``chunk_size``.

    The last chunk is shortened when ``chunk_size`` does not divide ``num_steps``. Returns the
    final state and all per-step losses.
    """
    chunk = config.num_steps if chunk_size is None else chunk_size
    check_int("chunk_size", chunk, 1)
    init_key, fit_key = jax.random.split(key)
    state = init(init_key, config, inputs, num_actions, valid)
    losses, done = [], 0
    while done < config.num_steps:
        steps = min(chunk, config.num_steps - done)
        fit_key, chunk_key = jax.random.split(fit_key)
        state, chunk_losses = fit(chunk_key, config, state, inputs, actions, valid, steps)
        losses.append(chunk_losses)
        done += steps
    return state, jnp.concatenate(losses)


def accuracy(
    state: PolicyState, inputs: jax.Array, actions: jax.Array, valid: jax.Array | None = None
) -> jax.Array:
    """Fraction of (valid) rows whose greedy action equals ``actions``."""
    pred = jnp.argmax(apply(state, inputs), axis=-1)
    hit = (pred == jnp.asarray(actions)).astype(jnp.float32)
    weight = jnp.ones_like(hit) if valid is None else jnp.asarray(valid, jnp.float32)
    return jnp.sum(hit * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def distillation_data(
    obs: jax.Array,
    actions: jax.Array,
    valid: jax.Array,
    latents: jax.Array,
    instance: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Flatten expert rollouts into the training rows ``(inputs, actions, valid)`` of :func:`fit`.

    ``obs`` (n, E, T, d), ``actions``/``valid`` (n, E, T): ``E`` episodes of ``T`` steps of ``n``
    groups. ``latents`` (m, k), one per instance; ``instance`` (n,) or (n, E, T) gives each group's
    or step's row of ``latents`` (default ``arange(n)``, requiring ``m == n``). Row
    ``(i * E + e) * T + t`` is ``concat(obs[i, e, t], latents[instance[i, e, t]])``. Returns inputs
    (n*E*T, d+k) float32, actions (n*E*T,) int32 and valid (n*E*T,) bool.
    """
    obs = jnp.asarray(obs, jnp.float32)
    latents = jnp.asarray(latents, jnp.float32)
    if obs.ndim != 4:
        raise ValueError(f"obs must have shape (n, E, T, d), got {obs.shape}")
    n, e, t, d = obs.shape
    for name, arr in (("actions", actions), ("valid", valid)):
        if jnp.shape(arr) != (n, e, t):
            raise ValueError(f"{name} must have shape ({n}, {e}, {t}), got {jnp.shape(arr)}")
    if latents.ndim != 2:
        raise ValueError(f"latents must have shape (m, k), got {latents.shape}")
    if instance is None:
        if latents.shape[0] != n:
            raise ValueError(f"latents must have {n} rows (one per group), got {latents.shape[0]}")
        instance = jnp.arange(n)
    instance = jnp.asarray(instance, jnp.int32)
    if instance.shape == (n,):
        instance = jnp.broadcast_to(instance[:, None, None], (n, e, t))
    if instance.shape != (n, e, t):
        raise ValueError(
            f"instance must have shape ({n},) or ({n}, {e}, {t}), got {instance.shape}"
        )
    k = latents.shape[1]
    w = latents[instance]
    inputs = jnp.concatenate([obs, w], axis=-1).reshape(n * e * t, d + k)
    return (
        inputs,
        jnp.asarray(actions).reshape(-1).astype(jnp.int32),
        jnp.asarray(valid).reshape(-1).astype(bool),
    )
