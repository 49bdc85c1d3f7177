"""The shared experiment runner: CLI, pipeline, results, table and figures.

Design notes: docs/design_notes/experiments.md#experimentsrunnerpy
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from dpt_jax import distributed
from dpt_jax.artifacts import MissingStage, StageCache
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.transfer import pipeline
from dpt_jax.transfer.config import BatchConfig, EvalConfig, OracleConfig, TransferConfig
from dpt_jax.transfer.domain import Domain
from experiments import cli, machine, outputs, overrides
from experiments.cli import CLIError
from experiments.document import results_document
from experiments.instances import parse_instances

PyTree = Any
# Three DAgger rounds in every domain: cloning never shows pi(s, w) the states a transfer episode
# reaches; chosen on HIV validation patients (docs/studies/relabelling_rounds.md).
DAGGER_ROUNDS = 3
INFER_NUM_SAMPLES = 10
"""Sampled networks per w_b re-fit in every domain (fixed for its steps)."""


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """What a domain module supplies to the runner."""

    name: str
    """Domain name (``hiv``, ``acrobot``, ``navigation``)."""
    build_domain: Callable[..., Domain]
    """``(num_test, test_instances, test_seed=None) -> Domain``; instances from --test-instances."""
    config: TransferConfig
    """The default budgets; ``--quick`` derives its own from them (``TransferConfig.quick``)."""
    paper: dict[str, Any]
    """The paper's Table 1 figures for this domain, for the report ({} for a family not in it)."""
    parse_instances: Callable[[Any], list[dict]] | None = None
    """Validate a --test-instances JSON document; raises ValueError naming the bad entry
    (default: ``experiments.instances.parse_instances(doc, name)``)."""
    panel_size: int = 20
    """Test instances of the panel drawn from the prior beside the default ones (with a
    ``panel_seed``; 0: none)."""
    quick_panel_size: int = 2
    """The panel's size with ``--quick``."""
    panel_runs: int = 1
    """Test-phase runs per panel instance: a panel's spread is across instances, and HiP-MDP's
    episodes cost seconds each (HIV: 6 s; 20 patients x 5 runs took 13 minutes here)."""
    panel_seed: int | None = None
    """The panel's fixed test seed (reported only: never used to choose settings)."""
    fixed_instances: bool = False
    """The default test instances are a fixed set (intervals resample runs, not instances)."""
    prog: str | None = None
    """The CLI's name in --help and usage (default ``python -m experiments.<name>``)."""
    description: str | None = None
    """The CLI's --help description (default: DPT vs HiP-MDP vs PCA on ``name``)."""
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None
    """Adds the module's own flags (parsed and ignored here; the module reads them itself)."""
    num_train: int | None = None
    """The default training batch size; set where ``build_domain`` takes ``num_train`` and
    ``prior`` (HIV, Acrobot), which enables ``--num-train`` and ``--presets-only``."""
    module: str | None = None
    """The module whose ``spec_from_argv(argv)`` builds this spec, for a spec that is no module's
    ``SPEC`` (gymnax): results.json names it so that ``experiments.variants`` rebuilds the run."""


def experiment_config(
    expert: DDQNConfig, *, hipmdp: tuple[int, int], oracle_snapshots: int | None,
    batch: dict[str, Any], test: dict[str, Any],
) -> TransferConfig:
    """A domain's default budgets around the choices every experiment shares: ``expert`` DDQN
    experts, HiP-MDP planning for ``hipmdp = (episodes per plan, buffer)``, an oracle fine-tuned
    from the best expert (``oracle_snapshots`` scoring episodes per chunk; None: fresh); ``batch``
    and ``test`` are the domain's own fields of ``BatchConfig`` and ``EvalConfig``."""
    episodes, buffer = hipmdp
    planner = dataclasses.replace(expert, num_episodes=episodes, buffer_capacity=buffer)
    oracle = OracleConfig()
    if oracle_snapshots is not None:
        oracle = OracleConfig(starts=("expert",), snapshot_episodes=oracle_snapshots)
    return TransferConfig(
        batch=BatchConfig(ddqn=expert, dagger_rounds=DAGGER_ROUNDS, **batch),
        eval=EvalConfig(infer_num_samples=INFER_NUM_SAMPLES, hipmdp_ddqn=planner, **test),
        oracle=oracle,
    )


def build_parser(spec: ExperimentSpec) -> argparse.ArgumentParser:
    """The command-line interface of ``python -m experiments.<domain>``."""
    p = cli.parser(
        spec.prog or f"python -m experiments.{spec.name}",
        spec.description
        or f"DPT vs HiP-MDP vs PCA on the {spec.name} HiP-MDP (Table 1 and Figure 2).",
    )
    if spec.add_arguments is not None:
        spec.add_arguments(p)
    cli.add_output(p, f"results.json, table.md, figures, artifacts/ (default runs/{spec.name}; "
                      f"runs/{spec.name}-quick with --quick)")
    p.add_argument("--replace", action="store_true",
                   help="write over a report of another configuration in --out")
    cli.add_seeds(p)
    cli.add_quick(p)
    p.add_argument(
        "--force", action="store_true",
        help="go on when no expert beats random and the best constant action on its own "
        "instance (the pre-flight check after the experts; implied by --quick, which warns)",
    )
    p.add_argument(
        "--panel", type=cli.int_at_least(0), default=None,
        help="size of the reported panel drawn from the prior with the domain's fixed panel "
        + (f"seed (default {spec.panel_size} beside the default test instances, "
           f"{spec.quick_panel_size} with --quick; 0: none)" if spec.panel_seed is not None
           else "seed (this domain has none)"),
    )
    p.add_argument(
        "--panel-runs", type=cli.int_at_least(1), default=None,
        help=f"test-phase runs per panel instance (default {spec.panel_runs}, at most --runs)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument("--num-test", type=cli.int_at_least(1), default=None,
                   help="draw this many new test instances from the prior instead of the defaults")
    g.add_argument("--test-instances", type=Path, default=None,
                   help="JSON file of test instances; reuses trained artifacts in --out")
    p.add_argument(
        "--artifacts", type=Path, default=None, metavar="DIR",
        help="reuse another run's batch phase, read-only (never written to): its directory (its "
        "artifacts/, or seed_N/artifacts per seed) or an artifacts folder; a stage it lacks for "
        "these settings is an error naming it. Everything else goes to --out",
    )
    p.add_argument(
        "--test-seed", type=cli.int_at_least(0), default=None,
        help="seed of the --num-test draw (default: the domain's fixed seed), e.g. for a "
        "validation set apart from the reported one",
    )
    if spec.num_train is not None:
        p.add_argument(
            "--num-train", type=cli.int_at_least(1), default=None,
            help=f"training instances (default {spec.num_train}, the paper's): the presets in "
            "order, then seeded draws from the prior; budgets counted over the batch grow with "
            "it (TransferConfig.for_batch)",
        )
        p.add_argument("--presets-only", action="store_true",
                       help="train on presets only: an error if --num-train asks for more")
    overrides.add_set(p, spec.config)
    cli.add_progress(p)
    p.add_argument(
        "--no-compile-cache", action="store_true",
        help="do not keep compiled XLA programs between runs (JAX's persistent compilation "
        "cache, kept in $XDG_CACHE_HOME/dpt_jax/jax, by default ~/.cache/dpt_jax/jax; "
        f"also: {machine.NO_COMPILE_CACHE}=1)",
    )
    cli.add_scale_out(p)
    return p


def parse_args(
    spec: ExperimentSpec, argv: list[str] | None, base: argparse.Namespace | None = None
) -> tuple[argparse.Namespace, Any]:
    """Parse and validate the CLI (over ``base``, another command line's flags: ``argv``
    changes them); returns (args, parsed test instances or None). Turns on the compilation
    cache (unless ``--no-compile-cache``) before anything compiles: JAX looks for its folder
    once, at a process's first compile."""
    args = build_parser(spec).parse_args(argv, namespace=base)
    machine.use_compile_cache(machine.compile_cache_dir(os.environ, args.no_compile_cache))
    if args.test_seed is not None and args.num_test is None:
        raise CLIError("--test-seed needs --num-test (it seeds that draw)")
    # the configuration as it will run: a bad --set is a one-line error before any work
    args.config = config_for(spec, args.quick, num_train(spec, args), args.overrides)
    runs = args.config.eval.num_runs
    if args.panel_runs is not None and args.panel_runs > runs:
        raise CLIError(f"--panel-runs {args.panel_runs} is more than the runs per test instance "
                       f"(eval.num_runs = {runs}, --runs)")
    args.out = cli.output_dir(args.out, Path("runs") / spec.name, args.quick)
    if args.artifacts is not None and not args.artifacts.is_dir():
        raise CLIError(f"--artifacts: {args.artifacts} is not a directory")
    instances = None
    if args.test_instances is not None:
        path = args.test_instances
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise CLIError(f"--test-instances: {path} does not exist") from err
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise CLIError(f"--test-instances: {path} is not valid JSON ({err})") from err
        parse = spec.parse_instances or (lambda d: parse_instances(d, spec.name))
        try:
            instances = parse(doc)
        except ValueError as err:
            raise CLIError(f"--test-instances: {path}: {err}") from err
    return args, instances


def num_train(spec: ExperimentSpec, args: argparse.Namespace) -> int | None:
    """The training batch size asked for (None for a domain without ``--num-train``)."""
    if spec.num_train is None:
        return None
    return spec.num_train if args.num_train is None else args.num_train


def build_domain(
    spec: ExperimentSpec, args: argparse.Namespace, num_test: int | None, instances: Any,
    test_seed: int | None = None,
) -> Domain:
    """``spec.build_domain`` with the CLI's training batch (``--num-train``, ``--presets-only``)."""
    if spec.num_train is None:
        return spec.build_domain(num_test, instances, test_seed=test_seed)
    return spec.build_domain(
        num_test, instances, test_seed=test_seed, num_train=num_train(spec, args),
        prior=not args.presets_only,
    )


def what_to_change(cfg: DDQNConfig) -> str:
    """The pre-flight stop's advice: the option that sets the experts' budget, and its value."""
    if cfg.num_steps:
        return f"--expert-steps (now {cfg.num_steps})"
    return f"--expert-episodes (now {cfg.num_episodes})"


def config_for(
    spec: ExperimentSpec, quick: bool, batch: int | None,
    leaves: list[overrides.Override] | tuple[overrides.Override, ...] = (),
) -> TransferConfig:
    """The domain's budgets (``--quick``: derived by ``TransferConfig.quick``) for a training
    batch of ``batch``, with the command line's ``--set`` leaves (a CLIError if one is not a
    field or out of its range)."""
    config = spec.config.quick() if quick else spec.config
    if batch is not None:
        config = config.for_batch(batch, spec.num_train)
    return overrides.apply(config, leaves)


def command(spec: ExperimentSpec, argv: list[str]) -> dict[str, Any]:
    """How to rebuild a run (results.json's ``command``, read by ``experiments.variants``): the
    experiment's module and its flags, paths made absolute."""
    paths = {o for a in build_parser(spec)._actions if a.type is Path for o in a.option_strings}
    flags, after_path = [], False
    for item in argv:
        flag, eq, value = item.partition("=")
        if after_path:
            item = str(Path(item).absolute())
        elif eq and flag in paths:
            item = f"{flag}={Path(value).absolute()}"
        after_path = item in paths
        flags.append(item)
    return {"module": experiment_module(spec), "argv": flags}


def experiment_module(spec: ExperimentSpec) -> str | None:
    """The importable module (or the .py file run as a program) whose ``SPEC`` is ``spec``, or
    ``spec.module`` (None: neither)."""
    if spec.module is not None:
        return spec.module
    for name, module in list(sys.modules.items()):
        if getattr(module, "SPEC", None) is spec:
            if name != "__main__":
                return name
            found = getattr(module, "__spec__", None)
            return found.name if found is not None else str(Path(module.__file__).absolute())
    return None


def panel_domain(spec: ExperimentSpec, args: argparse.Namespace) -> Domain | None:
    """The panel of test instances drawn from the prior with the domain's fixed panel seed."""
    size = args.panel
    if size is None and spec.panel_seed is None:
        return None  # a family without a prior to draw a panel from
    if size is None:  # default: only beside the default test instances
        default_set = args.num_test is None and args.test_instances is None
        size = (spec.quick_panel_size if args.quick else spec.panel_size) if default_set else 0
    if size == 0:
        return None
    if spec.panel_seed is None:
        raise CLIError(f"--panel: the {spec.name} domain has no prior to draw a panel from")
    panel = build_domain(spec, args, size, None, test_seed=spec.panel_seed)
    # its own names: the default instances' "new_patient_0" is another patient
    return dataclasses.replace(panel, test_names=tuple(f"panel_{i}" for i in range(size)))


def run_experiment(spec: ExperimentSpec, argv: list[str] | None = None) -> dict[str, Any]:
    """Parse ``argv``, run the whole pipeline (once per seed with ``--seeds``), write the outputs,
    and return results.json's dict (with ``--seeds``: aggregate.json's)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args, instances = parse_args(spec, argv)
    args.command = command(spec, argv)
    cli.initialize_distributed(args)
    if spec.num_train is not None:
        try:  # --presets-only past the presets: the family's one-line error, before any training
            build_domain(spec, args, 1, None)
        except ValueError as err:
            raise CLIError(f"--num-train: {err}") from err
    if distributed.is_primary():
        cli.check_output_dir(args.out)
    git = machine.git_state()  # the code as the run starts: later edits are not its code
    if args.seeds is None:
        return _run_one(spec, args, instances, args.seed, args.out, git)
    from experiments import aggregate

    dirs = []
    for i, seed in enumerate(args.seeds):
        if distributed.is_primary():
            print(f"[{spec.name}] seed {seed} ({i + 1} of {len(args.seeds)})", flush=True)
        _run_one(spec, args, instances, seed, args.out / f"seed_{seed}", git)
        dirs.append(args.out / f"seed_{seed}")
    if not distributed.is_primary():
        return {}
    return aggregate.write(args.out, dirs)


def _run_one(
    spec: ExperimentSpec, args: argparse.Namespace, instances: Any, seed: int, out: Path,
    git: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One seed's pipeline into ``out`` (``git``: the code's revision, for results.json)."""
    mesh = distributed.make_mesh() if args.shard or jax.process_count() > 1 else None
    primary = distributed.is_primary()
    config = args.config
    domain = build_domain(spec, args, args.num_test, instances, test_seed=args.test_seed)
    panel = panel_domain(spec, args)
    key = outputs.report_key(spec.name, config, seed, args.quick, domain, panel)
    if primary:
        outputs.refuse_other_report(out, key, args.replace)
        out.mkdir(parents=True, exist_ok=True)
    progress = cli.progress_factory(not args.no_progress and primary)
    log = lambda msg: primary and print(f"[{spec.name}] {msg}", flush=True)  # noqa: E731
    cache = StageCache(out / "artifacts", on_event=log)
    panel_runs = args.panel_runs
    if panel_runs is None:
        panel_runs = min(spec.panel_runs, config.eval.num_runs)
    source = outputs.source_cache(args.artifacts, seed, log)
    try:
        result = pipeline.run(
            domain, config, seed=seed, cache=cache, panel=panel, panel_runs=panel_runs,
            progress=progress, mesh=mesh, log=log, force=args.force or args.quick,
            what_to_change=what_to_change(config.batch.ddqn), batch_cache=source,
        )
    except MissingStage as err:
        if source is None:
            raise
        where = outputs.artifacts_dir(args.artifacts, seed)
        raise CLIError(
            f"--artifacts: {where} has no valid checkpoint of stage {err.name!r} for these "
            "settings (another configuration or seed trained it); run the batch phase there "
            "with these settings first, or leave out --artifacts"
        ) from None
    doc = {
        "domain": spec.name,
        "seed": seed,
        "test_seed": args.test_seed,
        "quick": bool(args.quick),
        "command": args.command,
        "report_key": key,
        "versions": machine.versions(),
        "machine": machine.processor(),
        **results_document(
            result, fixed_instances=spec.fixed_instances, sharded=mesh is not None, git=git,
        ),
    }
    if panel is not None:
        doc["panel"] = {"test_seed": spec.panel_seed, "role": "reported", **doc["panel"]}
    if not primary:
        return doc
    outputs.write_report(spec.paper, out, doc, log, one_seed=args.seeds is None)
    return doc


def main(spec: ExperimentSpec, argv: list[str] | None = None) -> int:
    """CLI entry point: returns the exit status (user errors: one line on stderr, status 2)."""
    return cli.exit_status(lambda: run_experiment(spec, argv))
