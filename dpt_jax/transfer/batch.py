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
from dpt_jax.artifacts import Stage, StageCache
from dpt_jax.envs.core import Trajectory
from dpt_jax.learn import bnn, pca
from dpt_jax.transfer import batch_data, distill, robust
from dpt_jax.transfer.batch_artifacts import BatchArtifacts, DistillStage, ExpertStage, PCAStage
from dpt_jax.transfer.config import BatchConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.experts import snapshot_key, train_dqns
from dpt_jax.transfer.keys import BatchKeys, batch_keys, expert_keys, robust_key
from dpt_jax.transfer.progress import Progress, null_progress
from dpt_jax.transfer.stages import batch_view, stage_slices

PyTree = Any
BNN_CHUNK_ALTERNATIONS = 5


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
    after_experts: Callable[[Stage], None] | None = None,
) -> tuple[BatchArtifacts, dict[str, Stage]]:
    """Run (or resume from ``cache``) the batch-phase stages for ``domain``.

    ``key``: the batch phase's key or its stage keys; ``cache``: where the stages are checkpointed
    (default: nothing kept); ``mesh``: shards the experts. ``after_experts(experts)`` runs once
    the experts are checkpointed; an exception there stops the phase with the experts kept.
    Each stage is handed its slice of ``config`` (:func:`~.stages.stage_slices`), the training
    side of ``domain`` (:func:`~.stages.batch_view`), its keys and its upstream stages, and is
    keyed by exactly those. Returns the artifacts and the stages (later stages name them).
    """
    keys = key if isinstance(key, BatchKeys) else batch_keys(key)
    cache = StageCache(None) if cache is None else cache
    cut, view = stage_slices(config), batch_view(domain)
    experts = cache.run(
        "experts", train_experts, view, keys.experts, cut["experts"], progress=progress,
        mesh=mesh,
    )
    check_faults("batch training", experts.value.faults, view.train_names)
    if after_experts is not None:
        after_experts(experts)
    memo: dict[str, Trajectory] = {}  # the distillation's and pi_PCA's rollouts, made once
    bnn_state = cache.run("bnn", _bnn, view, keys.bnn, cut["bnn"], experts, progress=progress)
    distilled = cache.run(
        "distill", _distill, view, keys.rollouts, keys.distill, cut["distill"], experts,
        bnn_state, version=2, progress=progress, memo=memo,
    )
    pca_stage = cache.run(
        "pca", _pca, view, keys.rollouts, keys.pca, cut["pca"], experts, progress=progress,
        memo=memo,
    )
    robust_stage = cache.run(
        "robust", robust.train_robust, view, robust_key(keys), cut["robust"], progress=progress
    )
    stages = {"experts": experts, "bnn_state": bnn_state, "distill": distilled, "pca": pca_stage,
              "robust": robust_stage}
    return BatchArtifacts(**{k: s.value for k, s in stages.items()}), stages


def _bnn(
    view: Domain, key: jax.Array, cfg: Any, experts: ExpertStage, *, progress: Progress
) -> bnn.BNNState:
    """Stage 2's compute: :func:`fit_model` on the experts' rows."""
    return fit_model(key, cfg.bnn, experts.bnn_data, view.env.num_actions, view.num_train,
                     progress)


def _rollouts(view: Domain, key: jax.Array, cfg: Any, experts: ExpertStage,
              memo: dict[str, Trajectory]) -> Trajectory:
    """The experts' rollouts the distillation and pi_PCA learn from (the same fields of each)."""
    if "r" not in memo:
        memo["r"] = distill.expert_rollouts(
            view, key, experts.q_params, cfg.ddqn, cfg.expert_rollout_episodes,
            cfg.expert_rollout_epsilon,
        )
    return memo["r"]


def _relabelling(view: Domain, cfg: Any, experts: ExpertStage,
                 latents: jax.Array) -> distill.Relabelling | None:
    if cfg.dagger_rounds == 0:
        return None
    run = distill.make_student_rollouts(
        view, latents, experts.q_params, cfg.ddqn, cfg.dagger_episodes, cfg.dagger_epsilon,
    )
    return distill.Relabelling(run, cfg.dagger_rounds, cfg.dagger_steps)


def _distill(
    view: Domain, rollouts_key: jax.Array, key: jax.Array, cfg: Any, experts: ExpertStage,
    bnn_state: bnn.BNNState, *, progress: Progress, memo: dict[str, Trajectory],
) -> DistillStage:
    """Stage 3's compute: pi(s, w) distilled from the experts at the BNN's latents."""
    r = _rollouts(view, rollouts_key, cfg, experts, memo)
    state, acc = distill.distill_ensemble(
        key, cfg.policy, r, bnn_state.latents, view.env.num_actions, cfg.distill_members,
        progress, relabelling=_relabelling(view, cfg, experts, bnn_state.latents),
    )
    return DistillStage(policy_state=state, accuracy=acc)


def _pca(
    view: Domain, rollouts_key: jax.Array, key: jax.Array, cfg: Any, experts: ExpertStage, *,
    progress: Progress, memo: dict[str, Trajectory],
) -> PCAStage:
    """Stage 4's compute: the PCA embedding of psi and pi_PCA(s, w_PCA) distilled on it."""
    n, dim = experts.psi.shape
    emb = pca.fit_pca(experts.psi, min(cfg.pca_components, max(1, n - 1), dim))
    latents = pca.project(emb, experts.psi)
    state, acc = distill.distill_ensemble(
        key, cfg.policy, _rollouts(view, rollouts_key, cfg, experts, memo), latents,
        view.env.num_actions, cfg.distill_members, progress, "distill pi_PCA(s, w_PCA)",
        _relabelling(view, cfg, experts, latents),
    )
    return PCAStage(embedding=emb, latents=latents, policy_state=state, accuracy=acc)


def check_faults(stage: str, faults: jax.Array, names: tuple[str, ...]) -> None:
    """Raise :class:`NumericalFault` naming the instances with faulted transitions."""
    bad = [f"{name} ({int(c)})" for name, c in zip(names, np.asarray(faults), strict=True) if c > 0]
    if bad:
        raise NumericalFault(
            f"{stage}: the simulator produced non-finite or non-physical states on "
            + ", ".join(bad)
            + "; these transitions were excluded from learning but the run is not trustworthy"
        )
