"""The shared experiment runner: CLI, batch phase, test phase, results, table and figures.

Each domain module (``experiments.hiv``, ``.acrobot``, ``.navigation``) supplies an
:class:`ExperimentSpec`; :func:`main` does the rest:

    python -m experiments.hiv [--quick] [--out DIR] [--seed N | --seeds 0,1,2] [--runs N]
                              [--num-test N [--test-seed S] | --test-instances FILE]
                              [--panel N] [--shard]
                              [--coordinator HOST:PORT --num-processes N --process-id I]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import jax

from dpt_jax import distributed
from dpt_jax.artifacts import ArtifactError, StageCache, atomic_write_json
from dpt_jax.transfer import pipeline
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.training import NumericalFault

PyTree = Any
METHODS = pipeline.METHODS

# Three DAgger rounds in every domain: cloning never shows pi(s, w) the states a transfer episode
# reaches; chosen on HIV validation patients (docs/results.md#relabelling-dagger-rounds).
DAGGER = {"dagger_rounds": 3}
QUICK_DAGGER = {"dagger_rounds": 1, "dagger_episodes": 2, "dagger_steps": 100}
"""The smallest relabelling that still runs every code path, for ``--quick``."""


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """What a domain module supplies to the runner."""

    name: str
    """Domain name (``hiv``, ``acrobot``, ``navigation``)."""
    build_domain: Callable[..., Domain]
    """``(num_test, test_instances, test_seed=None) -> Domain``; instances from --test-instances."""
    config: Callable[[bool], TransferConfig]
    """``quick -> TransferConfig``."""
    paper: dict[str, Any]
    """The paper's Table 1 figures for this domain, for the report."""
    parse_instances: Callable[[Any], list[dict]]
    """Validate a --test-instances JSON document; raises ValueError naming the bad entry."""
    extra_figures: Callable[..., list[str]] | None = None
    """Optional ``(out_dir, domain, artifacts, results) -> [png names]`` for domain figures."""
    panel_size: int = 0
    """Test instances of the panel drawn from the prior beside the default ones (0: none)."""
    quick_panel_size: int = 0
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


class CLIError(Exception):
    """A user error reported as one line and exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise CLIError(message)


def build_parser(spec: ExperimentSpec) -> argparse.ArgumentParser:
    """The command-line interface of ``python -m experiments.<domain>``."""
    p = _Parser(
        prog=spec.prog or f"python -m experiments.{spec.name}",
        description=spec.description
        or f"DPT vs HiP-MDP vs PCA on the {spec.name} HiP-MDP (Table 1 and Figure 2).",
    )
    if spec.add_arguments is not None:
        spec.add_arguments(p)
    p.add_argument(
        "--out",
        type=Path,
        default=Path("runs") / spec.name,
        help="output directory: results.json, table.md, figures, artifacts/",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of all learning randomness")
    p.add_argument(
        "--seeds",
        type=_seed_list,
        default=None,
        help="comma-separated seeds, e.g. 0,1,2: one pipeline per seed in OUT/seed_N (reused "
        "when checkpointed), then OUT/aggregate.json and aggregate.md over seeds x instances",
    )
    p.add_argument(
        "--panel",
        type=int,
        default=None,
        help="size of the reported panel drawn from the prior with the domain's fixed panel "
        f"seed (default {spec.panel_size} beside the default test instances, "
        f"{spec.quick_panel_size} with --quick; 0: none)",
    )
    p.add_argument(
        "--runs",
        type=int,
        default=None,
        help="test-phase runs per test instance (default 5; 2 with --quick)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="tiny budgets: the whole pipeline in about two minutes (smoke test)",
    )
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--num-test",
        type=int,
        default=None,
        help="draw this many new test instances from the prior instead of the defaults",
    )
    g.add_argument(
        "--test-instances",
        type=Path,
        default=None,
        help="JSON file of test instances; reuses trained artifacts in --out",
    )
    p.add_argument(
        "--test-seed",
        type=int,
        default=None,
        help="seed of the --num-test draw (default: the domain's fixed seed), e.g. for a "
        "validation set apart from the reported one",
    )
    p.add_argument(
        "--panel-runs",
        type=int,
        default=None,
        help=f"test-phase runs per panel instance (default {spec.panel_runs}, at most --runs)",
    )
    p.add_argument(
        "--hipmdp-episodes",
        type=int,
        default=None,
        help="simulated BNN episodes per HiP-MDP plan (default: the domain's, 10; the paper: 500)",
    )
    if spec.num_train is not None:
        p.add_argument(
            "--num-train",
            type=int,
            default=None,
            help=f"training instances (default {spec.num_train}, the paper's): the presets in "
            "order, then seeded draws from the prior; budgets counted over the batch grow with "
            "it (TransferConfig.for_batch)",
        )
        p.add_argument(
            "--presets-only",
            action="store_true",
            help="train on presets only: an error if --num-train asks for more",
        )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    p.add_argument(
        "--shard",
        action="store_true",
        help="shard the instance axis over all devices (implied with several processes)",
    )
    distributed.add_cli_flags(p)
    return p


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError as err:
        msg = f"expected comma-separated integers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from err
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"expected distinct seeds >= 0, got {text!r}")
    return seeds


def parse_args(spec: ExperimentSpec, argv: list[str] | None) -> tuple[argparse.Namespace, Any]:
    """Parse and validate the CLI; returns (args, parsed test instances or None)."""
    args = build_parser(spec).parse_args(argv)
    if args.runs is not None and args.runs < 1:
        raise CLIError(f"--runs must be >= 1, got {args.runs}")
    if args.num_test is not None and args.num_test < 1:
        raise CLIError(f"--num-test must be >= 1, got {args.num_test}")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    if args.hipmdp_episodes is not None and args.hipmdp_episodes < 1:
        raise CLIError(f"--hipmdp-episodes must be >= 1, got {args.hipmdp_episodes}")
    if args.panel_runs is not None and args.panel_runs < 1:
        raise CLIError(f"--panel-runs must be >= 1, got {args.panel_runs}")
    if args.panel is not None and args.panel < 0:
        raise CLIError(f"--panel must be >= 0, got {args.panel}")
    if args.test_seed is not None:
        if args.num_test is None:
            raise CLIError("--test-seed needs --num-test (it seeds that draw)")
        if args.test_seed < 0:
            raise CLIError(f"--test-seed must be >= 0, got {args.test_seed}")
    if getattr(args, "num_train", None) is not None and args.num_train < 1:
        raise CLIError(f"--num-train must be >= 1, got {args.num_train}")
    instances = None
    if args.test_instances is not None:
        path = args.test_instances
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise CLIError(f"--test-instances: {path} does not exist") from err
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise CLIError(f"--test-instances: {path} is not valid JSON ({err})") from err
        try:
            instances = spec.parse_instances(doc)
        except ValueError as err:
            raise CLIError(f"--test-instances: {path}: {err}") from err
    return args, instances


def _progress_factory(enabled: bool):
    from tqdm.auto import tqdm

    def make(total: int, desc: str):
        return tqdm(total=total, desc=desc, disable=not enabled, leave=True, dynamic_ncols=True)

    return make


def versions(extra: tuple[str, ...] = ()) -> dict[str, str]:
    """Versions of Python, the numerical stack and the ``extra`` packages."""
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "flax", "optax", "gymnasium", "numpy", "chex", "dpt_jax", *extra):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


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


def config_for(spec: ExperimentSpec, quick: bool, batch: int | None) -> TransferConfig:
    """The domain's budgets (``--quick`` or default) for a training batch of ``batch``."""
    config = spec.config(quick)
    if batch is None:
        return config
    return config.for_batch(batch, spec.num_train)


def _panel_domain(spec: ExperimentSpec, args: argparse.Namespace, quick: bool) -> Domain | None:
    """The panel of test instances drawn from the prior with the domain's fixed panel seed."""
    size = args.panel
    if size is None:  # default: only beside the default test instances
        default_set = args.num_test is None and args.test_instances is None
        size = (spec.quick_panel_size if quick else spec.panel_size) if default_set else 0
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
    args, instances = parse_args(spec, argv)
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (ValueError, RuntimeError) as err:
        raise CLIError(str(err)) from err
    if spec.num_train is not None:
        try:  # --presets-only past the presets: the family's one-line error, before any training
            build_domain(spec, args, 1, None)
        except ValueError as err:
            raise CLIError(f"--num-train: {err}") from err
    if args.seeds is None:
        return _run_one(spec, args, instances, args.seed, args.out)
    from experiments import aggregate

    dirs = []
    for i, seed in enumerate(args.seeds):
        if distributed.is_primary():
            print(f"[{spec.name}] seed {seed} ({i + 1} of {len(args.seeds)})", flush=True)
        _run_one(spec, args, instances, seed, args.out / f"seed_{seed}")
        dirs.append(args.out / f"seed_{seed}")
    if not distributed.is_primary():
        return {}
    return aggregate.write(args.out, dirs)


def _run_one(
    spec: ExperimentSpec, args: argparse.Namespace, instances: Any, seed: int, out: Path
) -> dict[str, Any]:
    """One seed's pipeline into ``out``."""
    mesh = distributed.make_mesh() if args.shard or jax.process_count() > 1 else None
    primary = distributed.is_primary()
    config = config_for(spec, args.quick, num_train(spec, args))
    if args.runs is not None:
        config = config.replace(num_runs=args.runs)
    elif args.quick:
        config = config.replace(num_runs=2)
    if args.hipmdp_episodes is not None:
        hip = dataclasses.replace(config.hipmdp_ddqn, num_episodes=args.hipmdp_episodes)
        config = config.replace(hipmdp_ddqn=hip)
    domain = build_domain(spec, args, args.num_test, instances, test_seed=args.test_seed)
    panel = _panel_domain(spec, args, args.quick)
    if primary:
        out.mkdir(parents=True, exist_ok=True)
    progress = _progress_factory(not args.no_progress and primary)
    log = lambda msg: primary and print(f"[{spec.name}] {msg}", flush=True)  # noqa: E731
    cache = StageCache(out / "artifacts", on_event=log)
    if jax.process_count() > 1:
        cache = distributed.PrimaryWritesCache(cache)
    panel_runs = args.panel_runs
    if panel_runs is None:
        panel_runs = min(spec.panel_runs, config.num_runs)
    doc = pipeline.run(
        domain, config, seed=seed, cache=cache, panel=panel, panel_runs=panel_runs,
        progress=progress, mesh=mesh, log=log, fixed_instances=spec.fixed_instances,
    )
    doc = {
        "domain": spec.name,
        "seed": seed,
        "test_seed": args.test_seed,
        "quick": bool(args.quick),
        "versions": versions(),
        **doc,
    }
    if panel is not None:
        doc["panel"] = {"test_seed": spec.panel_seed, "role": "reported", **doc["panel"]}
    if not primary:
        return doc
    atomic_write_json(out / "results.json", doc)
    from experiments import report

    report.write_table(out / "table.md", doc, spec.paper)
    figures = report.write_curves(out, doc)
    if spec.extra_figures is not None:
        figures += spec.extra_figures(out, domain, None, doc)
    written = [out / "results.json", out / "table.md", *(out / f for f in figures)]
    log("wrote " + ", ".join(str(p) for p in written))
    print(report.summary(doc), flush=True)
    for where, part in (("", doc), ("panel: ", doc.get("panel"))):
        for m in METHODS if part else ():
            if any(part["methods"][m]["faults"]):
                log(f"WARNING: {where}{m} hit numerical faults in some runs (see 'faults')")
    return doc


def exit_status(
    run: Callable[[], Any],
    interrupted: str = "interrupted; finished stages are checkpointed and will be reused",
    artifact_prefix: str = "artifact error",
    more: tuple[type[BaseException], ...] = (),
) -> int:
    """Run a CLI's work and map its errors to one stderr line and an exit status: user errors 2,
    numerical faults 3, artifact errors (and ``more``) 4, an interrupt 130."""
    try:
        run()
    except CLIError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NumericalFault as err:
        print(f"numerical fault: {err}", file=sys.stderr)
        return 3
    except (ArtifactError, *more) as err:
        print(f"{artifact_prefix}: {err}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        return 130
    return 0


def main(spec: ExperimentSpec, argv: list[str] | None = None) -> int:
    """CLI entry point: returns the exit status (user errors: one line on stderr, status 2)."""
    return exit_status(lambda: run_experiment(spec, argv))
