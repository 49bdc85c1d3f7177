"""The domain, its trained artifacts and the test-phase configuration the timings use.

Design notes: docs/design_notes/benchmarks.md#benchmarksdpt_vs_hipmdpartifactspy
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Any

from dpt_jax.artifacts import StageCache, StageRecord
from dpt_jax.transfer.batch import BatchArtifacts, train_batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.keys import stage_keys
from dpt_jax.transfer.stages import BATCH_STAGES, batch_identities
from experiments import cli
from experiments.overrides import Override
from experiments.runner import config_for

HIPMDP_ORIGINAL_EPISODES = 500
"""Simulated BNN episodes per HiP-MDP plan in the original code (HIPMDP_FACTS section 6)."""


@dataclasses.dataclass(frozen=True)
class Prepared:
    """What the timings of one domain run on."""

    domain: Domain
    artifacts: BatchArtifacts
    config: TransferConfig
    """The selected budgets' test phase with the artifacts' batch settings (their shapes)."""
    info: dict[str, Any]
    """Where the artifacts came from (results JSON ``artifacts``)."""


def artifact_dir(root: Path, name: str, quick: bool) -> Path:
    """Where ``python -m experiments.<name> [--quick]`` keeps its checkpoints under ``root``."""
    return cli.output_dir(None, Path(root) / name, quick) / "artifacts"


def missing_stage(domain: Domain, config: TransferConfig, seed: int, directory: Path) -> str | None:
    """The first batch stage of ``config`` not checkpointed in ``directory`` (None: all are)."""
    cache = StageCache(directory, mode="probe")
    ids = batch_identities(domain, config.batch, stage_keys(seed).batch)
    return next((s for s in BATCH_STAGES if not cache.has(s, getattr(ids, s))), None)


def prepare(name: str, args: Any, log) -> Prepared:
    """Domain, artifacts (loaded, or trained and checkpointed), config and their provenance.

    ``--quick``: the quick budgets' artifacts; otherwise the default budgets' when all
    stages exist (or ``--train-full``), else the quick budgets'. The test phase is always the
    selected budgets' (``--set``, ``--hipmdp-episodes``; else 500 without ``--quick``).
    """
    spec = importlib.import_module(f"experiments.{name}").SPEC
    domain = spec.build_domain(None, None)
    root, seed = args.artifacts_root, args.seed
    full, quick = config_for(spec, False, None), config_for(spec, True, None)
    info: dict[str, Any] = {"seed": seed, "budget": "quick" if args.quick else "default"}
    if not (args.quick or args.train_full):
        missing = missing_stage(domain, full, seed, artifact_dir(root, name, False))
        if missing is not None:
            info["budget"] = "quick"
            info["note"] = (
                f"default-budget artifacts absent (stage {missing!r} missing); using "
                "quick-budget artifacts with the default test-phase settings; run "
                f"`python -m experiments.{name}` first for trained ones"
            )
            log(info["note"])
    art_quick = info["budget"] == "quick"
    art_cfg, directory = quick if art_quick else full, artifact_dir(root, name, art_quick)
    records: list[StageRecord] = []
    # Default budgets found by the probe are only loaded: a corrupt one is an error, not hours
    # of training; the quick budgets (and --train-full) train what is missing.
    mode = "compute" if art_quick or args.train_full else "load"
    cache = StageCache(directory, mode=mode, on_event=log, on_stage=records.append)
    art, _ = train_batch(domain, art_cfg.batch, stage_keys(seed).batch, cache)
    trained = [r.name for r in records if r.status == "computed"]
    info.update(
        directory=str(directory),
        loaded_stages=[r.name for r in records if r.status == "loaded"],
        trained_stages=trained,
        train_s=sum(r.seconds for r in records if r.status == "computed"),
    )
    if trained:
        log(f"trained {trained} with {info['budget']} budgets in {info['train_s']:.1f} s")
    leaves = list(args.overrides)
    if not args.quick:  # the original's plans unless set
        leaves.insert(0, Override("eval.hipmdp_ddqn.num_episodes", str(HIPMDP_ORIGINAL_EPISODES),
                                  "the original's HiP-MDP episodes"))
    test = config_for(spec, args.quick, None, leaves)
    config = test.replace(batch=art_cfg.batch)
    return Prepared(domain, art, config, info)
