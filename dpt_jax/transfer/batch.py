"""The batch training phase of Algorithm 1, stage by stage, each stage checkpointed.

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferbatchpy
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from dpt_jax import distributed
from dpt_jax.artifacts import StageCache
from dpt_jax.envs.core import Trajectory
from dpt_jax.learn import bnn, pca
from dpt_jax.transfer import batch_data, distill, robust
from dpt_jax.transfer.batch_artifacts import BatchArtifacts, DistillStage, ExpertStage, PCAStage
from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.experts import dqn_template, snapshot_key, train_dqns
from dpt_jax.transfer.keys import BatchKeys, batch_keys, expert_keys, robust_key
from dpt_jax.transfer.progress import Progress, null_progress
from dpt_jax.transfer.stages import (
    BatchIdentities,
    batch_identities,
    batch_view,
    stage_slices,
)

PyTree = Any
BNN_CHUNK_ALTERNATIONS = 5
GREEDY_EVAL_EPISODES = 10
"""Episodes of each expert's greedy return when the distillation rollouts explore."""


class NumericalFault(RuntimeError):
    """A simulation produced a non-finite or non-physical state where none may be ignored."""


def train_experts(
    domain: Domain,
    key: jax.Array,
    config: BatchConfig,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
) -> ExpertStage:
    """Stage 1: the experts on ``domain``'s training instances, ``psi_n`` and the BNN's rows
    (an equal share of ``bnn_max_transitions`` per instance, uniform without replacement over
    its valid transitions), both gathered chunk by chunk on the device."""
    keys = expert_keys(key)
    snapshots = config.expert_snapshot_episodes
    data_key = snapshot_key(keys)[0] if snapshots else keys.subsample
    env, n = domain.env, domain.num_train
    per = max(1, config.bnn_max_transitions // n)
    rows = n if mesh is None else distributed.padded_size(n, mesh)  # the chunks' instance axis
    summary = {"s": batch_data.empty_summary(rows, per, env.obs_dim, env.num_actions)}

    def collect(first_episode: int, traj: Trajectory) -> None:
        offset = jnp.int32(first_episode * env.max_steps)
        summary["s"] = batch_data.add_chunk(
            summary["s"], jax.random.fold_in(data_key, first_episode), traj, offset,
            env.num_actions,
        )

    result = train_dqns(
        domain, keys, domain.train_params, config.ddqn, progress, mesh=mesh,
        snapshot_episodes=snapshots, on_chunk=collect,
    )
    s = summary["s"]
    if mesh is not None:  # drop the padding
        s = jax.tree_util.tree_map(lambda x: jnp.asarray(x), distributed.to_host(s, n))
    psi, rows = batch_data.finish_summary(s)
    return ExpertStage(
        q_params=result.q_params,
        episode_returns=result.episode_returns,
        reward_norm=result.reward_norm,
        bnn_data=rows,
        psi=psi,
        faults=result.faults,
        train_seconds=result.train_seconds,
    )


def fit_model(
    key: jax.Array,
    config: bnn.BNNConfig,
    data: bnn.TransitionData,
    num_actions: int,
    num_instances: int,
    progress: Progress = null_progress,
) -> bnn.BNNState:
    """Stage 2: fit the BNN and the latents on ``data`` for ``config.num_alternations``."""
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
            state, _ = bnn.fit(alt_key[None], config, state, data)
            bar.update(1)
        done += size
    bar.close()
    return state


def train_batch(
    domain: Domain,
    config: BatchConfig,
    key: jax.Array | BatchKeys,
    cache: StageCache | None = None,
    progress: Progress = null_progress,
    mesh: Mesh | None = None,
    after_experts: Callable[[ExpertStage, BatchIdentities], None] | None = None,
) -> tuple[BatchArtifacts, BatchIdentities]:
    """Run (or resume from ``cache``) the batch-phase stages for ``domain``.

    ``key``: the batch phase's key or its stage keys; ``cache``: where the stages are checkpointed
    (default: nothing kept); ``mesh``: shards the experts. ``after_experts(experts, ids)`` runs once
    the experts are checkpointed; an exception there stops the phase with the experts kept.
    Returns the artifacts and the stages' identities (the later stages name them as upstream).
    """
    keys = key if isinstance(key, BatchKeys) else batch_keys(key)
    cache = StageCache(None) if cache is None else cache
    ids = batch_identities(domain, config, keys)
    cut, view = stage_slices(config), batch_view(domain)
    del config, domain  # each stage reads its slice and the training side only (stages.py)
    env, n = view.env, view.num_train
    experts = cache.run(
        "experts", ids.experts,
        lambda: train_experts(view, keys.experts, cut["experts"], progress, mesh),
        lambda: expert_template(view, cut["experts"]),
    )
    check_faults("batch training", experts.faults, view.train_names)
    if after_experts is not None:
        after_experts(experts, ids)
    bnn_cfg = cut["bnn"].bnn
    bnn_state = cache.run(
        "bnn", ids.bnn,
        lambda: fit_model(keys.bnn, bnn_cfg, experts.bnn_data, env.num_actions, n, progress),
        lambda: jax.eval_shape(
            lambda: bnn.init(keys.bnn, bnn_cfg, experts.bnn_data, env.num_actions, n)
        ),
    )
    rollouts_memo: dict[str, Trajectory] = {}

    def rollouts(cfg) -> Trajectory:  # the distillation's and pi_PCA's (same fields of each)
        if "r" not in rollouts_memo:
            rollouts_memo["r"] = distill.expert_rollouts(
                view, keys.rollouts, experts.q_params, cfg.ddqn,
                cfg.expert_rollout_episodes, cfg.expert_rollout_epsilon,
            )
        return rollouts_memo["r"]

    def relabelling(cfg, latents: jax.Array):
        if cfg.dagger_rounds == 0:
            return None
        run = distill.make_student_rollouts(
            view, latents, experts.q_params, cfg.ddqn, cfg.dagger_episodes, cfg.dagger_epsilon,
        )
        return distill.Relabelling(run, cfg.dagger_rounds, cfg.dagger_steps)

    def run_distill(cfg) -> DistillStage:
        r = rollouts(cfg)
        state, acc = distill.distill_ensemble(
            keys.distill, cfg.policy, r, bnn_state.latents, env.num_actions,
            cfg.distill_members, progress,
            relabelling=relabelling(cfg, bnn_state.latents),
        )
        greedy = r
        if cfg.expert_rollout_epsilon > 0:
            greedy = distill.expert_rollouts(
                view, keys.rollouts, experts.q_params, cfg.ddqn,
                min(cfg.expert_rollout_episodes, GREEDY_EVAL_EPISODES),
            )
        return DistillStage(
            policy_state=state,
            greedy_returns=jnp.mean(greedy.episode_return, axis=1),
            accuracy=acc,
        )

    dcfg = cut["distill"]
    distill_stage = cache.run(
        "distill", ids.distill, lambda: run_distill(dcfg),
        lambda: DistillStage(
            policy_state=distill.policy_template(
                dcfg.policy, env, bnn_state.latents.shape[1], dcfg.distill_members
            ),
            greedy_returns=_sds((n,)),
            accuracy=_sds(()),
        ),
    )

    def run_pca(cfg) -> PCAStage:
        k = pca_template(cfg, env, experts.psi).latents.shape[1]
        emb = pca.fit_pca(experts.psi, k)
        latents = pca.project(emb, experts.psi)
        state, acc = distill.distill_ensemble(
            keys.pca, cfg.policy, rollouts(cfg), latents, env.num_actions,
            cfg.distill_members, progress, "distill pi_PCA(s, w_PCA)",
            relabelling(cfg, latents),
        )
        return PCAStage(embedding=emb, latents=latents, policy_state=state, accuracy=acc)

    pcfg = cut["pca"]
    pca_stage = cache.run(
        "pca", ids.pca, lambda: run_pca(pcfg), lambda: pca_template(pcfg, env, experts.psi)
    )
    robust_cfg = cut["robust"]
    robust_stage = cache.run(
        "robust", ids.robust,
        lambda: robust.train_robust(view, robust_key(keys), robust_cfg, progress),
        lambda: robust.robust_template(view, robust_cfg),
    )
    art = BatchArtifacts(
        experts=experts, bnn_state=bnn_state, distill=distill_stage, pca=pca_stage,
        robust=robust_stage,
    )
    return art, ids


def _sds(shape: tuple[int, ...], dtype: Any = jnp.float32) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(shape, dtype)


def expert_template(domain: Domain, config: BatchConfig) -> ExpertStage:
    """The structure and shapes of :func:`train_experts`' output, computed without training."""
    dqn = dqn_template(domain, domain.train_params, config.ddqn)
    n, d = domain.num_train, domain.env.obs_dim
    return ExpertStage(
        q_params=dqn.q_params,
        episode_returns=dqn.episode_returns,
        reward_norm=dqn.reward_norm,
        bnn_data=batch_data.data_template(n, d, config.bnn_max_transitions),
        psi=_sds((n, domain.env.num_actions * d)),
        faults=dqn.faults,
        train_seconds=dqn.train_seconds,
    )


def pca_template(config: BatchConfig, env: Any, psi: jax.Array) -> PCAStage:
    """The structure of :func:`train_batch`'s PCA stage."""
    n, dim = psi.shape
    k = min(config.pca_components, max(1, n - 1), dim)
    return PCAStage(
        embedding=pca.PCAEmbedding(
            mean=_sds((dim,)), components=_sds((dim, k)), singular_values=_sds((k,))
        ),
        latents=_sds((n, k)),
        policy_state=distill.policy_template(config.policy, env, k, config.distill_members),
        accuracy=_sds(()),
    )


def check_faults(stage: str, faults: jax.Array, names: tuple[str, ...]) -> None:
    """Raise :class:`NumericalFault` naming the instances with faulted transitions."""
    bad = [f"{name} ({int(c)})" for name, c in zip(names, np.asarray(faults), strict=True) if c > 0]
    if bad:
        raise NumericalFault(
            f"{stage}: the simulator produced non-finite or non-physical states on "
            + ", ".join(bad)
            + "; these transitions were excluded from learning but the run is not trustworthy"
        )
