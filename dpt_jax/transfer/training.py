"""The batch training phase of Algorithm 1, stage by stage, each stage checkpointed.

1. ``experts``: one Double DQN per training instance, all trained at once (``vmap``), epsilon-greedy
   down to ``eps_min``. Their transitions are the batch D; their greedy networks are the experts
   (the last ones, or with ``expert_snapshot_episodes`` the best-scoring of every chunk's).
2. ``bnn``: the BB-alpha BNN and the latents ``w_n`` fitted on (a capped subsample of) D.
3. ``distill``: each expert rolled for ``expert_rollout_episodes`` episodes in its instance
   (greedy, or epsilon-greedy with greedy labels when ``expert_rollout_epsilon > 0``); one policy
   ``pi(s, w)`` distilled from all of them with ``w = w_n`` (``distill_members`` networks, each
   fitted with its own key, acting on their mean log-probabilities).
4. ``pca``: ``psi_n`` from all of D, the PCA basis, and ``pi_PCA(s, w_PCA)`` from the same rollouts.

Each stage's checkpoint key covers its own configuration and its upstream stages' keys, so a
changed setting retrains exactly what it invalidates; a killed run resumes after its last finished
stage (see :mod:`dpt_jax.artifacts`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh

from dpt_jax import distributed
from dpt_jax.artifacts import StageCache, config_key
from dpt_jax.envs.core import Trajectory, batch_rollout, rollout
from dpt_jax.learn import bnn, ddqn, pca, policy
from dpt_jax.learn.reward_stats import random_policy_reward_stats
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.episode import epsilon_greedy

PyTree = Any
Progress = Callable[[int, str], Any]
"""``(total, description) -> bar`` with ``update(n)`` and ``close()`` (tqdm's interface)."""

EXPERT_CHUNK_EPISODES = 25
BNN_CHUNK_ALTERNATIONS = 5
GREEDY_EVAL_EPISODES = 10
"""Episodes of each expert's greedy return when the distillation rollouts explore."""


class NumericalFault(RuntimeError):
    """A simulation produced a non-finite or non-physical state where none may be ignored."""


@struct.dataclass
class ExpertStage:
    """Stage 1's output: the experts and what the later stages need of the batch D."""

    q_params: PyTree
    episode_returns: jax.Array
    reward_norm: jax.Array
    bnn_data: bnn.TransitionData
    psi: jax.Array
    faults: jax.Array
    train_seconds: jax.Array


@struct.dataclass
class DistillStage:
    """Stage 3's output."""

    policy_state: policy.PolicyState
    """The distilled members, stacked (leading axis ``distill_members``; see policy.stack)."""
    greedy_returns: jax.Array
    accuracy: jax.Array


@struct.dataclass
class PCAStage:
    """Stage 4's output."""

    embedding: pca.PCAEmbedding
    latents: jax.Array
    policy_state: policy.PolicyState
    """The distilled members of pi_PCA, stacked like :attr:`DistillStage.policy_state`."""
    accuracy: jax.Array


@struct.dataclass
class BatchArtifacts:
    """Everything the test phase needs from the batch phase."""

    experts: ExpertStage
    bnn_state: bnn.BNNState
    distill: DistillStage
    pca: PCAStage


def _null_progress(total: int, desc: str):
    class _Bar:
        def update(self, n: int = 1) -> None:
            pass

        def close(self) -> None:
            pass

    return _Bar()


def reward_normalization(
    domain: Domain, key: jax.Array, params: PyTree, mesh: Mesh | None = None
) -> jax.Array:
    """Per-instance (mu, sigma) of the random policy's step reward, or (0, 1) when unused.

    With ``mesh`` the instances are sharded over its devices (:mod:`dpt_jax.distributed`).
    """
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    if not domain.normalize_rewards:
        return jnp.tile(jnp.asarray([0.0, 1.0], jnp.float32), (n, 1))
    keys = jax.random.split(key, n)
    stats = jax.jit(jax.vmap(lambda k, p: random_policy_reward_stats(domain.env, k, p)))
    if mesh is None:
        return stats(keys, params)
    placed, _ = distributed.pad_and_shard((keys, params), mesh)
    return jnp.asarray(distributed.to_host(stats(*placed), n))


def train_experts(
    domain: Domain,
    key: jax.Array,
    params: PyTree,
    config: ddqn.DDQNConfig,
    bnn_max_transitions: int,
    progress: Progress = _null_progress,
    desc: str = "experts",
    mesh: Mesh | None = None,
    snapshot_episodes: int = 0,
    init_q_params: PyTree | None = None,
) -> ExpertStage:
    """Train one DDQN per instance in ``params`` (vmapped), in chunks of episodes for progress.

    With ``snapshot_episodes > 0``, each instance's online network is scored after every chunk by
    its mean greedy return over that many episodes (a non-finite or faulted episode scores
    ``-inf``) and the best-scoring network is kept (ties go to the later chunk); otherwise the
    last one. A DDQN's greedy policy can collapse between chunks late in training.

    With ``init_q_params`` (leading axis n) each DDQN starts from those networks (online and
    target) instead of a fresh initialization; with snapshots on, the starting network is scored
    too, so the kept network is never worse than the start on its scoring episodes.

    With ``mesh`` the instance axis of keys, params and learner states is padded and sharded over
    its devices (:mod:`dpt_jax.distributed`); the results are the unsharded ones, padding dropped.
    """
    env = domain.env
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    norm_key, init_key, train_key, sub_key = jax.random.split(key, 4)
    if snapshot_episodes:
        sub_key, eval_key = jax.random.split(sub_key)
    reward_norm = reward_normalization(domain, norm_key, params, mesh)
    if mesh is None:
        place, fetch = (lambda tree: tree), jax.device_get
    else:
        place = lambda tree: distributed.pad_and_shard(tree, mesh)[0]  # noqa: E731
        fetch = lambda tree: distributed.to_host(tree, n)  # noqa: E731
    run_params, run_norm = place((params, reward_norm))
    trainer = ddqn.make_train(config, env)
    state = jax.jit(jax.vmap(trainer.init))(place(jax.random.split(init_key, n)), run_params)
    if init_q_params is not None:
        warm = place(jax.tree_util.tree_map(jnp.asarray, init_q_params))
        state = state.replace(online_params=warm, target_params=warm)
    chunk = min(EXPERT_CHUNK_EPISODES, config.num_episodes)
    run_chunk = jax.jit(
        jax.vmap(lambda s, k, p, r: trainer.train_episodes(s, k, p, r, chunk)),
    )
    tail = config.num_episodes % chunk
    run_tail = jax.jit(jax.vmap(lambda s, k, p, r: trainer.train_episodes(s, k, p, r, tail)))
    num_chunks = -(-config.num_episodes // chunk)
    if snapshot_episodes:
        keep_best = _snapshot_keeper(env, trainer, snapshot_episodes)
        eval_keys = jax.random.split(eval_key, num_chunks)
        best_params = state.online_params
        best_score = place(jnp.full((n,), -jnp.inf, jnp.float32))
        if init_q_params is not None:  # a fresh branch of the key: the chunks' keys are unchanged
            best_params, best_score = keep_best(
                best_params, best_score, state.online_params,
                place(jax.random.split(jax.random.fold_in(eval_key, num_chunks), n)), run_params,
            )
    bar = progress(config.num_episodes, f"{desc}: DDQN x{n}")
    returns, trajs = [], []
    start = time.perf_counter()
    done = 0
    for i, chunk_key in enumerate(jax.random.split(train_key, num_chunks)):
        size = min(chunk, config.num_episodes - done)
        fn = run_chunk if size == chunk else run_tail
        state, chunk_returns, chunk_traj = fn(
            state, place(jax.random.split(chunk_key, n)), run_params, run_norm
        )
        if snapshot_episodes:
            best_params, best_score = keep_best(
                best_params, best_score, state.online_params,
                place(jax.random.split(eval_keys[i], n)), run_params,
            )
        returns.append(np.asarray(fetch(chunk_returns)))
        trajs.append(fetch(chunk_traj))
        done += size
        bar.update(size)
    bar.close()
    seconds = time.perf_counter() - start
    traj = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *trajs)
    faults = np.sum(traj.fault & traj.valid, axis=(1, 2))
    psi = jax.vmap(lambda o, a, no, v: pca.transition_features(o, a, no, v, env.num_actions))(
        traj.obs, traj.action, traj.next_obs, traj.valid & ~traj.fault
    )
    data = subsample_transitions(sub_key, traj, bnn_max_transitions)
    q_params = best_params if snapshot_episodes else state.online_params
    if mesh is not None:
        q_params = jax.tree_util.tree_map(jnp.asarray, fetch(q_params))
    return ExpertStage(
        q_params=q_params,
        episode_returns=jnp.asarray(np.concatenate(returns, axis=1)),
        reward_norm=reward_norm,
        bnn_data=data,
        psi=psi,
        faults=jnp.asarray(faults),
        train_seconds=jnp.asarray(seconds, jnp.float32),
    )


def _snapshot_keeper(env: Any, trainer: ddqn.DDQNTrainer, episodes: int):
    """Jitted ``(best, best_score, online, keys, params) -> (best, best_score)``, per instance."""

    def score(q_params, key, p):
        greedy = lambda k, obs: trainer.act(q_params, k, obs, jnp.asarray(0.0))  # noqa: E731
        traj = jax.vmap(lambda k: rollout(env, greedy, k, p))(jax.random.split(key, episodes))
        ret = jnp.mean(traj.episode_return)
        ok = jnp.isfinite(ret) & ~jnp.any(traj.any_fault)
        return jnp.where(ok, ret, -jnp.inf)

    def keep(best, best_score, online, keys, params):
        scores = jax.vmap(score)(online, keys, params)
        better = scores >= best_score
        pick = lambda o, b: jnp.where(better.reshape((-1,) + (1,) * (o.ndim - 1)), o, b)  # noqa: E731
        return jax.tree_util.tree_map(pick, online, best), jnp.maximum(scores, best_score)

    return jax.jit(keep)


def subsample_transitions(key: jax.Array, traj: Trajectory, cap: int) -> bnn.TransitionData:
    """Flatten per-instance trajectories (n, E, T, ...) into at most ``cap`` transitions.

    Each instance contributes an equal share (``cap // n``), drawn uniformly without replacement
    from its valid, fault-free transitions; instances with fewer keep all of theirs. Rows are
    padded to a fixed size with ``valid=False``.
    """
    n = np.asarray(traj.obs).shape[0]
    per = max(1, cap // n)
    keys = jax.random.split(key, n)
    flat = {
        name: np.asarray(getattr(traj, name)).reshape(
            (n, -1) + np.asarray(getattr(traj, name)).shape[3:]
        )
        for name in ("obs", "action", "next_obs")
    }
    ok = np.asarray(traj.valid & ~traj.fault).reshape(n, -1)
    chosen = np.zeros((n, per), np.int64)
    valid = np.zeros((n, per), bool)
    for i in range(n):
        idx = np.flatnonzero(ok[i])
        if idx.size > per:
            idx = np.sort(idx[np.asarray(jax.random.permutation(keys[i], idx.size))[:per]])
        chosen[i, : idx.size] = idx
        valid[i, : idx.size] = True
    rows = np.arange(n)[:, None]
    take = lambda x: x[rows, chosen].reshape((n * per,) + x.shape[2:])  # noqa: E731
    return bnn.TransitionData(
        obs=jnp.asarray(take(flat["obs"]), jnp.float32),
        action=jnp.asarray(take(flat["action"]), jnp.int32),
        next_obs=jnp.asarray(take(flat["next_obs"]), jnp.float32),
        instance=jnp.asarray(np.repeat(np.arange(n), per), jnp.int32),
        valid=jnp.asarray(valid.reshape(-1)),
    )


def fit_model(
    key: jax.Array,
    config: bnn.BNNConfig,
    data: bnn.TransitionData,
    num_actions: int,
    num_instances: int,
    progress: Progress = _null_progress,
) -> bnn.BNNState:
    """Fit the BNN and the latents on ``data`` for ``config.num_alternations`` (chunked)."""
    init_key, fit_key = jax.random.split(key)
    state = bnn.init(init_key, config, data, num_actions, num_instances)
    total = config.num_alternations
    chunk = min(BNN_CHUNK_ALTERNATIONS, total)
    bar = progress(total, "BNN + latents: alternations")
    done = 0
    for chunk_key in jax.random.split(fit_key, -(-total // chunk)):
        size = min(chunk, total - done)
        # one call per alternation (the bar advances), keys as one call for the whole chunk
        for alt_key in jax.random.split(chunk_key, size):
            state, _ = bnn.fit_alternations(alt_key[None], config, state, data)
            bar.update(1)
        done += size
    bar.close()
    return state


def _with_expert_labels(trainer: ddqn.DDQNTrainer, q_params: PyTree, traj: Trajectory):
    """``traj`` with ``action`` replaced by the expert's greedy action in every visited state."""
    greedy = jnp.argmax(trainer.q_values(q_params, traj.obs), axis=-1).astype(jnp.int32)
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

    Actions are epsilon-greedy (greedy at the default ``epsilon=0``), but the returned
    ``action`` field always holds the expert's greedy action in the visited state: with
    ``epsilon > 0`` the rollouts visit more states while the labels stay the expert's choice.
    """
    env = domain.env
    trainer = ddqn.make_train(config, env)
    n = domain.num_train
    eps = jnp.asarray(epsilon, jnp.float32)

    def per_instance(k, qp, p):
        pol = lambda pk, obs: trainer.act(qp, pk, obs, eps)  # noqa: E731
        keys = jax.random.split(k, episodes)
        traj = batch_rollout(
            env,
            pol,
            keys,
            jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (episodes,) + jnp.shape(x)), p),
        )
        return _with_expert_labels(trainer, qp, traj)

    return jax.jit(jax.vmap(per_instance))(jax.random.split(key, n), q_params, domain.train_params)


def make_student_rollouts(
    domain: Domain,
    latents: jax.Array,
    q_params: PyTree,
    config: ddqn.DDQNConfig,
    episodes: int,
    epsilon: float = 0.0,
) -> Callable[[jax.Array, policy.PolicyState], Trajectory]:
    """``rollouts(key, policy_state)``: the distilled policy's episodes, labelled by the experts.

    In instance ``n`` each episode acts epsilon-greedily with ``pi(s, w)`` at one latent drawn
    uniformly from those the test phase acts at (the mean of ``latents``, where ``w_b`` starts,
    and each row of ``latents``, near which a re-fit lands), so the rollouts visit the states a
    transfer episode reaches before and after ``w_b`` settles. The returned ``action`` field
    holds expert ``n``'s greedy action in every visited state (DAgger's labels, Ross et al. 2011).
    Leaves (n, E, T, ...). Jitted once, with the policy an argument: every round reuses the
    compiled rollout.
    """
    env = domain.env
    trainer = ddqn.make_train(config, env)
    starts = jnp.concatenate([jnp.mean(latents, axis=0, keepdims=True), latents], axis=0)
    n = domain.num_train

    def per_episode(k, policy_state, qp, p):
        pick_key, run_key = jax.random.split(k)
        w = starts[jax.random.randint(pick_key, (), 0, starts.shape[0])]

        def pol(pk, obs):
            return epsilon_greedy(pk, policy.act(policy_state, obs, w), epsilon, env.num_actions)

        traj = rollout(env, pol, run_key, p)
        return _with_expert_labels(trainer, qp, traj)

    def per_instance(k, policy_state, qp, p):
        keys = jax.random.split(k, episodes)
        return jax.vmap(per_episode, in_axes=(0, None, None, None))(keys, policy_state, qp, p)

    @jax.jit
    def rollouts(key: jax.Array, policy_state: policy.PolicyState) -> Trajectory:
        return jax.vmap(per_instance, in_axes=(0, None, 0, 0))(
            jax.random.split(key, n), policy_state, q_params, domain.train_params
        )

    return rollouts


@dataclasses.dataclass(frozen=True)
class Relabelling:
    """DAgger rounds of :func:`distill`: ``rollouts(key, state)`` gives new labelled episodes."""

    rollouts: Callable[[jax.Array, policy.PolicyState], Trajectory]
    """``(key, current policy) -> Trajectory`` with leaves (n, E, T, ...) and expert labels."""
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
    progress: Progress = _null_progress,
    desc: str = "distill pi(s, w)",
    relabelling: Relabelling | None = None,
) -> tuple[policy.PolicyState, jax.Array]:
    """Fit ``pi(s, w)`` to the experts' actions with ``w = latents[n]``: (state, accuracy).

    With ``relabelling``, each round after the first fit adds the rows of
    ``relabelling.rollouts`` (the current policy's own episodes, labelled by the experts) to the
    data and fits on all of them. The first round allocates the rows of every round, masked
    until filled, so the refits compile once. The accuracy is over all rows.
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
    progress: Progress = _null_progress,
    desc: str = "distill pi(s, w)",
    relabelling: Relabelling | None = None,
) -> tuple[policy.PolicyState, jax.Array]:
    """``members`` runs of :func:`distill`, stacked (see policy.stack): (members, mean accuracy).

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
    return policy.stack(states), jnp.mean(jnp.stack(accuracies))


def train_batch(
    domain: Domain,
    key: jax.Array,
    config: TransferConfig,
    cache: StageCache,
    progress: Progress = _null_progress,
    mesh: Mesh | None = None,
) -> BatchArtifacts:
    """Run (or resume) the four batch-phase stages for ``domain`` (experts sharded on ``mesh``)."""
    k_experts, k_bnn, k_roll, k_distill, k_pca = jax.random.split(key, 5)
    env = domain.env
    n = domain.num_train
    base = {
        "domain": domain.name,
        "env": env.spec,
        "train_params": domain.train_params,
        "key": np.asarray(jax.random.key_data(key)) if _is_typed(key) else np.asarray(key),
    }
    experts_cfg = {
        **base,
        "ddqn": config.ddqn,
        "bnn_max_transitions": config.bnn_max_transitions,
        **expert_snapshot_fields(config),
    }
    experts = cache.run(
        "experts",
        experts_cfg,
        lambda: train_experts(
            domain,
            k_experts,
            domain.train_params,
            config.ddqn,
            config.bnn_max_transitions,
            progress,
            mesh=mesh,
            snapshot_episodes=config.expert_snapshot_episodes,
        ),
        lambda: expert_stage_template(
            domain, domain.train_params, config.ddqn, config.bnn_max_transitions
        ),
    )
    _check_faults("batch training", experts.faults, domain.train_names)
    bnn_cfg = {"experts": config_key(experts_cfg), "bnn": bnn_training_fields(config.bnn)}
    bnn_state = cache.run(
        "bnn",
        bnn_cfg,
        lambda: fit_model(k_bnn, config.bnn, experts.bnn_data, env.num_actions, n, progress),
        lambda: jax.eval_shape(
            lambda: bnn.init(k_bnn, config.bnn, experts.bnn_data, env.num_actions, n)
        ),
    )
    rollouts_cfg = {
        "experts": config_key(experts_cfg),
        "episodes": config.expert_rollout_episodes,
        "epsilon": config.expert_rollout_epsilon,
    }
    if config.dagger_rounds:  # absent when off, so plain distillation keeps its checkpoints
        rollouts_cfg["dagger"] = {
            "rounds": config.dagger_rounds,
            "episodes": config.dagger_episodes,
            "steps": config.dagger_steps,
            "epsilon": config.test_epsilon,
        }
    # always keyed: policies are stored stacked, so no pre-ensemble checkpoint may load as one
    members_cfg = {"members": config.distill_members}
    rollouts_cache: dict[str, Trajectory] = {}

    def rollouts() -> Trajectory:
        if "r" not in rollouts_cache:
            rollouts_cache["r"] = expert_rollouts(
                domain, k_roll, experts.q_params, config.ddqn, config.expert_rollout_episodes,
                config.expert_rollout_epsilon,
            )
        return rollouts_cache["r"]

    def relabelling(latents: jax.Array) -> Relabelling | None:
        if config.dagger_rounds == 0:
            return None

        run = make_student_rollouts(
            domain, latents, experts.q_params, config.ddqn, config.dagger_episodes,
            config.test_epsilon,
        )
        return Relabelling(run, config.dagger_rounds, config.dagger_steps)

    def run_distill() -> DistillStage:
        r = rollouts()
        state, acc = distill_ensemble(
            k_distill, config.policy, r, bnn_state.latents, env.num_actions,
            config.distill_members, progress, relabelling=relabelling(bnn_state.latents),
        )
        greedy = r
        if config.expert_rollout_epsilon > 0:
            greedy = expert_rollouts(
                domain, k_roll, experts.q_params, config.ddqn,
                min(config.expert_rollout_episodes, GREEDY_EVAL_EPISODES),
            )
        return DistillStage(
            policy_state=state,
            greedy_returns=jnp.mean(greedy.episode_return, axis=1),
            accuracy=acc,
        )

    distill_stage = cache.run(
        "distill",
        {**rollouts_cfg, "bnn": config_key(bnn_cfg), "policy": config.policy, **members_cfg},
        run_distill,
        lambda: DistillStage(
            policy_state=policy_template(
                config.policy, env, bnn_state.latents.shape[1], config.distill_members
            ),
            greedy_returns=_sds((n,)),
            accuracy=_sds(()),
        ),
    )

    def run_pca() -> PCAStage:
        k = pca_template(config, env, experts.psi).latents.shape[1]
        emb = pca.fit_pca(experts.psi, k)
        latents = pca.project(emb, experts.psi)
        state, acc = distill_ensemble(
            k_pca,
            config.policy,
            rollouts(),
            latents,
            env.num_actions,
            config.distill_members,
            progress,
            "distill pi_PCA(s, w_PCA)",
            relabelling(latents),
        )
        return PCAStage(embedding=emb, latents=latents, policy_state=state, accuracy=acc)

    pca_stage = cache.run(
        "pca",
        {**rollouts_cfg, "k": config.pca_components, "policy": config.policy, **members_cfg},
        run_pca,
        lambda: pca_template(config, env, experts.psi),
    )
    return BatchArtifacts(
        experts=experts, bnn_state=bnn_state, distill=distill_stage, pca=pca_stage
    )


def expert_snapshot_fields(config: TransferConfig) -> dict[str, Any]:
    """The snapshot setting for an experts' (or the oracle's) checkpoint key: absent when off, so
    last-network checkpoints keep the keys they had before the option existed."""
    if not config.expert_snapshot_episodes:
        return {}
    return {"snapshot_episodes": config.expert_snapshot_episodes}


def bnn_training_fields(config: bnn.BNNConfig) -> dict[str, Any]:
    """The BNN settings the batch fit depends on (test-time ``infer_*`` settings left out), so
    changing how ``w_b`` is inferred never retrains the model."""
    fields = dataclasses.asdict(config)
    return {k: v for k, v in fields.items() if not k.startswith("infer_")}


def _sds(shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(shape, dtype)


def expert_stage_template(
    domain: Domain, params: PyTree, config: ddqn.DDQNConfig, cap: int
) -> ExpertStage:
    """The structure and shapes of :func:`train_experts`' output, computed without training."""
    env = domain.env
    n = jax.tree_util.tree_leaves(params)[0].shape[0]
    trainer = ddqn.make_train(config, env)
    keys = jax.random.split(jax.random.key(0), n)
    q_params = jax.eval_shape(jax.vmap(trainer.init), keys, params).online_params
    rows = n * max(1, cap // n)
    d = env.obs_dim
    return ExpertStage(
        q_params=q_params,
        episode_returns=_sds((n, config.num_episodes)),
        reward_norm=_sds((n, 2)),
        bnn_data=bnn.TransitionData(
            obs=_sds((rows, d)),
            action=_sds((rows,), jnp.int32),
            next_obs=_sds((rows, d)),
            instance=_sds((rows,), jnp.int32),
            valid=_sds((rows,), jnp.bool_),
        ),
        psi=_sds((n, env.num_actions * d)),
        faults=_sds((n,), jnp.int32),
        train_seconds=_sds(()),
    )


def policy_template(
    config: policy.PolicyConfig, env: Any, latent_dim: int, members: int = 1
) -> policy.PolicyState:
    """The structure of ``members`` stacked distilled policies on ``[obs, w]`` inputs."""
    inputs = jnp.zeros((2, env.obs_dim + latent_dim), jnp.float32)
    key = jax.random.key(0)
    one = lambda: policy.init(key, config, inputs, env.num_actions, latent_dim=latent_dim)  # noqa: E731
    return jax.eval_shape(lambda: policy.stack([one()] * members))


def pca_template(config: TransferConfig, env: Any, psi: jax.Array) -> PCAStage:
    """The structure of :func:`train_batch`'s PCA stage."""
    n, dim = psi.shape
    k = min(config.pca_components, max(1, n - 1), dim)
    return PCAStage(
        embedding=pca.PCAEmbedding(
            mean=_sds((dim,)), components=_sds((dim, k)), singular_values=_sds((k,))
        ),
        latents=_sds((n, k)),
        policy_state=policy_template(config.policy, env, k, config.distill_members),
        accuracy=_sds(()),
    )


def _is_typed(key: jax.Array) -> bool:
    return jnp.issubdtype(key.dtype, jax.dtypes.prng_key)


def _check_faults(stage: str, faults: jax.Array, names: tuple[str, ...]) -> None:
    bad = [f"{name} ({int(c)})" for name, c in zip(names, np.asarray(faults), strict=True) if c > 0]
    if bad:
        raise NumericalFault(
            f"{stage}: the simulator produced non-finite or non-physical states on "
            + ", ".join(bad)
            + "; these transitions were excluded from learning but the run is not trustworthy"
        )
