"""A scaling study's settings, from the command line, and what they make of each point (N, seed).

    python -m experiments.scaling --domain hiv --num-train 10,20,40,80 [--seeds 0,1,2]
           [--num-test 20] [--test-seed S] [--out DIR] [--quick] [--with-hipmdp] [--shard]

Design notes: docs/design_notes/experiments.md#experimentsscalingstudypy
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

from jax.sharding import Mesh

from dpt_jax import distributed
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
    cli.add_runs(p, DEFAULT_RUNS, str(DEFAULT_RUNS))
    cli.add_output(p, "scaling.json, scaling.md, scaling_num_train.png, points/ (default "
                      "runs/scaling_<domain>; runs/scaling_<domain>-quick with --quick)")
    p.add_argument("--artifacts", type=Path, default=None,
                   help="checkpoint directory of the batch phases (default OUT/artifacts); share "
                   "it between a validation and a reported panel to train each batch once")
    cli.add_budgets(p)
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
    overrides.add_set(p)
    cli.add_progress(p)
    return p


@dataclasses.dataclass(frozen=True)
class Study:
    """A scaling study's settings, validated from the CLI."""

    domain: str
    num_train: tuple[int, ...]
    seeds: tuple[int, ...]
    num_test: int
    test_seed: int
    runs: int
    out: Path
    artifacts: Path
    quick: bool = False
    with_hipmdp: bool = False
    progress: bool = True
    batch_only: bool = False
    fixed_policy_steps: bool = False
    available_only: bool = False
    oracle_num_train: int | None = None
    hipmdp_episodes: int | None = None
    overrides: tuple[tuple[str, str], ...] = ()
    """``--set`` leaves, applied to every batch size's configuration."""
    shard: bool = False
    """Shard the instance axis over every local device (batch phases, oracle, test phase)."""

    def mesh(self) -> Mesh | None:
        """The device mesh of ``--shard`` (None: one device)."""
        return distributed.make_mesh() if self.shard else None

    @property
    def spec(self) -> runner.ExperimentSpec:
        """The experiment module's spec (``experiments.hiv.SPEC``, ...)."""
        return importlib.import_module(f"experiments.{self.domain}").SPEC

    @property
    def role(self) -> str:
        """What the panel is for: ``validation``, ``reported`` or ``other``."""
        if self.test_seed == VALIDATION_TEST_SEED:
            return "validation"
        return "reported" if self.test_seed == self.spec.panel_seed else "other"

    @property
    def methods(self) -> tuple[str, ...]:
        """The scored methods, in table order."""
        return ("DPT", "PCA", "robust") + (("HiP-MDP",) if self.with_hipmdp else ())

    @property
    def oracle_source(self) -> tuple[int, int]:
        """(N, seed) of the batch whose experts the oracle starts from."""
        n = self.oracle_num_train if self.oracle_num_train is not None else max(self.num_train)
        return n, self.seeds[0]

    def config(self, n: int) -> TransferConfig:
        """The budgets of batch size ``n``: the domain's, grown for the batch."""
        spec = self.spec
        config = runner.config_for(
            spec, self.quick, n, self.runs, self.hipmdp_episodes, set_leaves=self.overrides
        )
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
    """Parse and validate the CLI (one-line CLIError on bad input)."""
    args = build_parser().parse_args(argv)
    if args.oracle_num_train is not None and args.oracle_num_train not in args.num_train:
        raise CLIError(
            f"--oracle-num-train must be one of --num-train, got {args.oracle_num_train}"
        )
    if args.batch_only and args.available_only:
        raise CLIError("--batch-only and --available-only exclude each other")
    spec = importlib.import_module(f"experiments.{args.domain}").SPEC
    out = cli.output_dir(args.out, Path("runs") / f"scaling_{args.domain}", args.quick)
    default_num_test = 2 if args.quick else DEFAULT_NUM_TEST
    study = Study(
        domain=args.domain,
        num_train=tuple(sorted(args.num_train)),
        seeds=tuple(cli.seeds(args)),
        num_test=args.num_test or default_num_test,
        test_seed=spec.panel_seed if args.test_seed is None else args.test_seed,
        runs=args.runs,
        out=out,
        artifacts=args.artifacts or out / "artifacts",
        quick=args.quick,
        with_hipmdp=args.with_hipmdp,
        progress=not args.no_progress,
        batch_only=args.batch_only,
        fixed_policy_steps=args.fixed_policy_steps,
        available_only=args.available_only,
        oracle_num_train=args.oracle_num_train,
        hipmdp_episodes=args.hipmdp_episodes,
        overrides=tuple(overrides.split(args.overrides)),
        shard=args.shard,
    )
    study.config(study.num_train[0])  # a bad --set is a one-line error before anything trains
    return study
