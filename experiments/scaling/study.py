"""A scaling study's settings, from the command line, and what they make of each point (N, seed).

    python -m experiments.scaling --domain hiv --num-train 10,20,40,80 [--seeds 0,1,2]
           [--num-test 20] [--test-seed S] [--out DIR] [--quick] [--with-hipmdp] [--shard]

Design notes: docs/design_notes/experiments.md#experimentsscalingstudypy
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from pathlib import Path

from jax.sharding import Mesh

from dpt_jax import distributed
from dpt_jax.transfer import methods
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.families import VALIDATION_TEST_SEED
from experiments import cli, overrides, runner
from experiments.cli import CLIError

DOMAINS = ("hiv", "acrobot")
"""Domains with a prior to grow the batch from."""
DEFAULT_NUM_TEST = 20
"""Panel size by default (2 with --quick)."""
DEFAULT_RUNS = 1
"""Test-phase runs per panel instance: the spread is across instances (see ExperimentSpec)."""


def build_parser() -> cli.Parser:
    """The command-line interface of ``python -m experiments.scaling``."""
    p = cli.parser(
        "python -m experiments.scaling",
        "DPT's transfer against the number of training instances N: one batch phase per N and "
        "seed, DPT and PCA on one shared panel, scores against the best known policy with 95%% "
        "bootstrap intervals; scaling.json, scaling.md, scaling_num_train.png.",
    )
    p.add_argument("--domain", choices=DOMAINS, default="hiv", help="the family (default hiv)")
    p.add_argument("--num-train", type=cli.int_list(1), required=True,
                   help="comma-separated training batch sizes, e.g. 10,20,40,80")
    cli.add_seeds(p)
    p.add_argument("--num-test", type=cli.int_at_least(1), default=None,
                   help=f"panel size (default {DEFAULT_NUM_TEST}; 2 with --quick)")
    p.add_argument(
        "--test-seed", type=cli.int_at_least(0), default=None,
        help="seed of the panel's draw (default: the domain's reported panel seed; "
        f"{VALIDATION_TEST_SEED} is the validation panel settings are chosen on)",
    )
    cli.add_output(p, "scaling.json, scaling.md, scaling_num_train.png, points/ (default "
                      "runs/scaling_<domain>; runs/scaling_<domain>-quick with --quick)")
    p.add_argument("--artifacts", type=Path, default=None,
                   help="checkpoint directory of the batch phases (default OUT/artifacts); share "
                   "it between a validation and a reported panel to train each batch once")
    cli.add_quick(p)
    p.add_argument("--with-hipmdp", action="store_true", help="run the HiP-MDP baseline too")
    p.add_argument("--fixed-policy-steps", action="store_true",
                   help="keep the paper batch's distillation steps (policy.num_steps, "
                   "dagger_steps) at every N, the rest of TransferConfig.for_batch applied (a "
                   "lever to measure; experts and BNN are shared with the default's checkpoints)")
    p.add_argument("--batch-only", action="store_true",
                   help="train (or resume) the batch phases and stop: e.g. one seed per process "
                   "sharing --artifacts and --out, then one run with every seed evaluates")
    p.add_argument("--available-only", action="store_true",
                   help="train nothing: evaluate the (N, seed) points whose batch phase is "
                   "checkpointed and list the others in scaling.json as missing")
    p.add_argument("--oracle-num-train", type=cli.int_at_least(1), default=None,
                   help="the batch whose experts (first seed) the oracle is fine-tuned from "
                   "(default the largest N); fix it to add N later without re-evaluating points")
    cli.add_shard(p)
    overrides.add_set(p, aliases=("--runs", "--hipmdp-episodes"), defaults=[
        overrides.Override("eval.num_runs", str(DEFAULT_RUNS), "the study's runs per instance")])
    cli.add_progress(p)
    return p


class Study(argparse.Namespace):
    """A scaling study: its parsed command line (:func:`parse_args`), and what the settings make
    of each point. Every TransferConfig leaf comes from ``overrides`` (``--set``, ``--runs``)."""

    def mesh(self) -> Mesh | None:
        """The device mesh of ``--shard`` (None: one device)."""
        return distributed.make_mesh() if self.shard else None

    @property
    def spec(self) -> runner.ExperimentSpec:
        """The experiment module's spec (``experiments.hiv.SPEC``, ...)."""
        return importlib.import_module(f"experiments.{self.domain}").SPEC

    @property
    def progress(self) -> bool:
        """Progress bars shown."""
        return not self.no_progress

    @property
    def runs(self) -> int:
        """Test-phase runs per panel instance."""
        return self.config(self.num_train[0]).eval.num_runs

    @property
    def role(self) -> str:
        """What the panel is for: ``validation``, ``reported`` or ``other``."""
        if self.test_seed == VALIDATION_TEST_SEED:
            return "validation"
        return "reported" if self.test_seed == self.spec.panel_seed else "other"

    @property
    def methods(self) -> tuple[str, ...]:
        """The registry's scored default methods, in its order (HiP-MDP only ``--with-hipmdp``)."""
        scored = methods.scored(methods.names())
        return tuple(m for m in scored if m != "HiP-MDP" or self.with_hipmdp)

    @property
    def oracle_source(self) -> tuple[int, int]:
        """(N, seed) of the batch whose experts the oracle starts from."""
        n = self.oracle_num_train if self.oracle_num_train is not None else max(self.num_train)
        return n, self.seeds[0]

    def config(self, n: int) -> TransferConfig:
        """The budgets of batch size ``n``: the domain's, grown for the batch."""
        spec = self.spec
        config = runner.config_for(spec, self.quick, n, self.overrides)
        if self.fixed_policy_steps:
            base = runner.config_for(spec, self.quick, None).batch
            config = config.replace(
                **{"batch.policy": base.policy, "batch.dagger_steps": base.dagger_steps}
            )
        return config

    def panel(self, n: int) -> Domain:
        """The shared panel with the first ``n`` training instances (names ``panel_i``)."""
        domain = self.spec.build_domain(
            self.num_test, None, test_seed=self.test_seed, num_train=n
        )
        names = tuple(f"panel_{i}" for i in range(self.num_test))
        return dataclasses.replace(domain, test_names=names)


def parse_args(argv: list[str] | None) -> Study:
    """Parse and validate the CLI (one-line CLIError on bad input): the flags, with the defaults
    that depend on others filled in."""
    study = build_parser().parse_args(argv, namespace=Study())
    if study.oracle_num_train is not None and study.oracle_num_train not in study.num_train:
        raise CLIError(
            f"--oracle-num-train must be one of --num-train, got {study.oracle_num_train}"
        )
    if study.batch_only and study.available_only:
        raise CLIError("--batch-only and --available-only exclude each other")
    study.num_train = tuple(sorted(study.num_train))
    study.seeds = tuple(cli.seeds(study))
    if study.num_test is None:
        study.num_test = 2 if study.quick else DEFAULT_NUM_TEST
    if study.test_seed is None:
        study.test_seed = study.spec.panel_seed
    study.out = cli.output_dir(study.out, Path("runs") / f"scaling_{study.domain}", study.quick)
    study.artifacts = study.artifacts or study.out / "artifacts"
    study.config(study.num_train[0])  # a bad --set is a one-line error before anything trains
    return study
