"""Distillation of the experts into one policy pi(s, w) (and pi_PCA): rollouts of the experts
in their instances, behaviour cloning of their greedy actions with ``w = w_n``, optional DAgger
relabelling rounds and an ensemble of members fitted with their own keys."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from dpt_jax import compile_cache
from dpt_jax.envs.core import Trajectory, rollout, stack_trees
from dpt_jax.learn import ddqn, policy
from dpt_jax.transfer import play
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.progress import Progress, null_progress

PyTree = Any


def _with_expert_labels(hidden: tuple[int, ...], q_params: PyTree, traj: Any):
    """``traj`` with ``action`` replaced by the expert's greedy action in every visited state."""
    greedy = jnp.argmax(ddqn.q_values(hidden, q_params, traj.obs), axis=-1).astype(jnp.int32)
    return traj.replace(action=greedy)


def expert_rollouts(
    domain: Domain,
    key: jax.Array,
    q_params: PyTree,
    config: ddqn.DDQNConfig,
    episodes: int,
    epsilon: float = 0.0,
) -> Trajectory:
    """Episodes of each expert in its own instance: leaves (n, E, T, ...).

    Actions are epsilon-greedy (greedy at the default ``epsilon=0``); the returned ``action`` field
    always holds the expert's greedy action in the visited state.
    """
    act = ddqn.GreedyAct(config.hidden, domain.env.num_actions, float(epsilon))
    keys = play.episode_keys(jax.random.split(key, domain.num_train), episodes)
    traj = play.player(domain.env, act, trajectories=True)(q_params, keys, domain.train_params)
    return jax.vmap(lambda qp, t: _with_expert_labels(config.hidden, qp, t))(q_params, traj)


def make_student_rollouts(
    domain: Domain,
    latents: jax.Array,
    q_params: PyTree,
    config: ddqn.DDQNConfig,
    episodes: int,
    epsilon: float = 0.0,
) -> Callable[[jax.Array, policy.PolicyState], Trajectory]:
    """``rollouts(key, policy_state)``: the distilled policy's episodes, labelled by the experts.

    In instance ``n`` each episode acts epsilon-greedily with ``pi(s, w)`` at a latent drawn
    uniformly from the mean of ``latents`` and its rows; ``action`` holds expert ``n``'s greedy
    action. Leaves (n, E, T, ...); ``rollouts.compiled`` is the one jitted function.
    Design notes: docs/design_notes/transfer.md#make_student_rollouts
    """
    run = _student_rollouts_fn(domain.env, config, episodes, float(epsilon))

    def rollouts(key: jax.Array, policy_state: policy.PolicyState) -> Trajectory:
        return run(key, policy_state, latents, q_params, domain.train_params)

    rollouts.compiled = run  # type: ignore[attr-defined]
    return rollouts


@compile_cache.builder
def _student_rollouts_fn(env: Any, config: ddqn.DDQNConfig, episodes: int, epsilon: float):
    def per_episode(k, policy_state, starts, qp, p):
        pick_key, run_key = jax.random.split(k)
        w = starts[jax.random.randint(pick_key, (), 0, starts.shape[0])]

        def pol(pk, obs):
            greedy = policy.act(policy_state, obs, w)
            return ddqn.epsilon_greedy(pk, greedy, epsilon, env.num_actions)

        traj = rollout(env, pol, run_key, p)
        return _with_expert_labels(config.hidden, qp, traj)

    def per_instance(k, policy_state, starts, qp, p):
        keys = jax.random.split(k, episodes)
        return jax.vmap(per_episode, in_axes=(0, None, None, None, None))(
            keys, policy_state, starts, qp, p
        )

    @jax.jit
    def run(key, policy_state, latents, q_params, params) -> Trajectory:
        starts = jnp.concatenate([jnp.mean(latents, axis=0, keepdims=True), latents], axis=0)
        n = latents.shape[0]
        return jax.vmap(per_instance, in_axes=(0, None, None, 0, 0))(
            jax.random.split(key, n), policy_state, starts, q_params, params
        )

    return run


@dataclasses.dataclass(frozen=True)
class Relabelling:
    """DAgger rounds of :func:`distill`: ``rollouts(key, state)`` gives new labelled episodes."""

    rollouts: Callable[[jax.Array, policy.PolicyState], Any]
    """``(key, current policy) -> Trajectory`` with leaves (n, E, T, ...) and expert labels, each
    row at its instance's latent."""
    rounds: int
    """Number of rounds."""
    steps: int
    """Gradient steps on all rows after each round."""


def distill(
    key: jax.Array,
    config: policy.PolicyConfig,
    rollouts: Trajectory,
    latents: jax.Array,
    num_actions: int,
    progress: Progress = null_progress,
    desc: str = "distill pi(s, w)",
    relabelling: Relabelling | None = None,
) -> tuple[policy.PolicyState, jax.Array]:
    """Fit ``pi(s, w)`` to the experts' actions with ``w = latents[n]``: (state, accuracy).

    With ``relabelling``, each round after the first fit adds the rows of
    ``relabelling.rollouts`` and fits on all of them. The accuracy is over all rows.
    Design notes: docs/design_notes/transfer.md#distill
    """
    n = latents.shape[0]
    instance = jnp.broadcast_to(jnp.arange(n)[:, None, None], rollouts.action.shape)
    inputs, actions, valid = policy.distillation_data(
        rollouts.obs, rollouts.action, rollouts.valid & ~rollouts.fault, latents, instance
    )
    rounds = 0 if relabelling is None else relabelling.rounds
    base_rows = inputs.shape[0]
    init_key, fit_key, dagger_key = jax.random.split(key, 3)
    state = policy.init(init_key, config, inputs, num_actions, valid, latent_dim=latents.shape[1])
    chunks = 10
    per = max(1, config.num_steps // chunks)
    extra = 0 if relabelling is None else rounds * relabelling.steps
    bar = progress(per * chunks + extra, desc)
    for chunk_key in jax.random.split(fit_key, chunks):
        state, _ = policy.fit(chunk_key, config, state, inputs, actions, valid, per)
        bar.update(per)
    for r, round_key in enumerate(jax.random.split(dagger_key, rounds)):
        roll_key, fit_key = jax.random.split(round_key)
        new = relabelling.rollouts(roll_key, state)
        rows = policy.distillation_data(new.obs, new.action, new.valid & ~new.fault, latents)
        round_rows = rows[0].shape[0]
        if r == 0:
            inputs, actions, valid = (
                jnp.concatenate([a, jnp.zeros((rounds * round_rows,) + a.shape[1:], a.dtype)])
                for a in (inputs, actions, valid)
            )
        start = base_rows + r * round_rows
        inputs, actions, valid = (
            jax.lax.dynamic_update_slice(a, b, (start,) + (0,) * (a.ndim - 1))
            for a, b in zip((inputs, actions, valid), rows, strict=True)
        )
        state, _ = policy.fit(fit_key, config, state, inputs, actions, valid, relabelling.steps)
        bar.update(relabelling.steps)
    bar.close()
    return state, policy.accuracy(state, inputs, actions, valid)


def distill_ensemble(
    key: jax.Array,
    config: policy.PolicyConfig,
    rollouts: Trajectory,
    latents: jax.Array,
    num_actions: int,
    members: int,
    progress: Progress = null_progress,
    desc: str = "distill pi(s, w)",
    relabelling: Relabelling | None = None,
) -> tuple[policy.PolicyState, jax.Array]:
    """``members`` runs of :func:`distill`, stacked (``stack_trees``): (members, mean accuracy).

    Member 0 uses ``key`` itself (so one member is exactly :func:`distill`), member ``j`` the key
    ``fold_in(key, j)``: its own initialization, minibatches, jitter and relabelling episodes.
    """
    states, accuracies = [], []
    for j in range(members):
        member_key = key if j == 0 else jax.random.fold_in(key, j)
        label = desc if members == 1 else f"{desc} [{j + 1}/{members}]"
        state, acc = distill(
            member_key, config, rollouts, latents, num_actions, progress, label, relabelling
        )
        states.append(state)
        accuracies.append(acc)
    return stack_trees(states), jnp.mean(jnp.stack(accuracies))
