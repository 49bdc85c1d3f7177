"""The flags every command shares (experiments, the scaling study, the benchmarks), their parsing
into one-line errors, and the mapping of errors to exit statuses.

Design notes: docs/design_notes/experiments.md#experimentsclipy
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dpt_jax import distributed
from dpt_jax.artifacts import ArtifactError
from dpt_jax.transfer.batch import NumericalFault
from dpt_jax.transfer.preflight import ExpertsDidNotLearn


class CLIError(Exception):
    """A user error reported as one line and exit status 2."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one :class:`CLIError` line (no usage dump)."""

    def error(self, message: str) -> None:  # noqa: D102
        raise CLIError(message)


def parser(prog: str, description: str) -> Parser:
    """A command's parser."""
    return Parser(prog=prog, description=description)


def int_at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an integer ``>= low``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def int_list(low: int) -> Callable[[str], list[int]]:
    """An argparse type: distinct comma-separated integers ``>= low``, in the given order."""

    def parse(text: str) -> list[int]:
        values = []
        for part in (part.strip() for part in text.split(",")):
            try:
                values.append(int(part))
            except ValueError:
                what = "an empty element" if not part else f"{part!r} is not an integer"
                raise argparse.ArgumentTypeError(f"expected distinct integers >= {low} separated "
                                                 f"by commas, got {text!r}: {what}") from None
        if len(set(values)) != len(values) or min(values) < low:
            raise argparse.ArgumentTypeError(f"expected distinct integers >= {low}, got {text!r}")
        return values

    return parse


def add_output(p: argparse.ArgumentParser, what: str) -> None:
    """``--out DIR`` (its default depends on ``--quick``: see :func:`output_dir`)."""
    p.add_argument("--out", type=Path, default=None, help=f"output directory: {what}")


def output_dir(out: Path | None, default: Path, quick: bool) -> Path:
    """``--out``, or ``default`` (``default-quick`` with ``--quick``, so a smoke test never
    writes over a full run's report)."""
    if out is not None:
        return out
    return default.with_name(default.name + "-quick") if quick else default


def check_output_dir(path: Path) -> None:
    """A one-line CLIError unless ``path`` is (or can be made) a writable directory."""
    if path.exists() and not path.is_dir():
        raise CLIError(f"--out: {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CLIError(f"--out: cannot create {path} ({err.strerror or err})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise CLIError(f"--out: {path} is not writable")


def add_seeds(p: argparse.ArgumentParser) -> None:
    """``--seed N`` and ``--seeds 0,1,2``."""
    p.add_argument("--seed", type=int_at_least(0), default=0,
                   help="seed of all learning randomness (default 0)")
    p.add_argument("--seeds", type=int_list(0), default=None,
                   help="comma-separated seeds, e.g. 0,1,2: one pipeline per seed (default: "
                   "--seed's one)")


def seeds(args: argparse.Namespace) -> list[int]:
    """The seeds asked for (``--seeds``, else ``--seed``)."""
    return list(args.seeds) if args.seeds is not None else [args.seed]


def add_quick(p: argparse.ArgumentParser) -> None:
    """``--quick``."""
    p.add_argument("--quick", action="store_true",
                   help="every budget capped (TransferConfig.quick): a smoke test of every code "
                   "path in minutes; its scores mean nothing")


def add_progress(p: argparse.ArgumentParser) -> None:
    """``--no-progress``."""
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")


def add_shard(p: argparse.ArgumentParser) -> None:
    """``--shard``: the instance axis over every local device."""
    p.add_argument("--shard", action="store_true",
                   help="shard the instance axis over all devices (implied with several "
                   "processes)")


def add_scale_out(p: argparse.ArgumentParser) -> None:
    """``--shard`` and the multi-process flags (:mod:`dpt_jax.distributed`)."""
    add_shard(p)
    add_distributed_flags(p)


def add_distributed_flags(parser: argparse.ArgumentParser) -> None:
    """``--coordinator``, ``--num-processes``, ``--process-id``: the settings of
    :func:`dpt_jax.distributed.initialize` (JAX's standard ones)."""
    env = distributed
    parser.add_argument("--coordinator", default=None, help="HOST:PORT of process 0's "
                        f"coordinator (multi-host; default ${env.ENV_COORDINATOR})")
    parser.add_argument("--num-processes", type=int, default=None, help="number of processes "
                        f"of a multi-host run (default ${env.ENV_NUM_PROCESSES})")
    parser.add_argument("--process-id", type=int, default=None, help="this process's index in "
                        f"[0, num-processes) (default ${env.ENV_PROCESS_ID})")


def initialize_distributed(args: argparse.Namespace) -> None:
    """Start JAX's distributed runtime from the flags (before anything touches a device)."""
    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    except (ValueError, RuntimeError) as err:
        raise CLIError(str(err)) from err


def progress_factory(enabled: bool):
    """tqdm bars (or hidden ones) in the :data:`dpt_jax.transfer.progress.Progress` protocol."""
    from tqdm.auto import tqdm

    def make(total: int, desc: str):
        return tqdm(total=total, desc=desc, disable=not enabled, leave=True, dynamic_ncols=True)

    return make


def exit_status(
    run: Callable[[], Any],
    interrupted: str = "interrupted; finished stages are checkpointed and will be reused",
    artifact_prefix: str = "artifact error",
    more: tuple[type[BaseException], ...] = (),
) -> int:
    """Run a CLI's work and map its errors to one stderr line and an exit status: user errors 2,
    numerical faults 3, artifact errors (and ``more``) 4, experts that did not learn 5 (the
    pre-flight check), an interrupt 130."""
    try:
        run()
    except CLIError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NumericalFault as err:
        print(f"numerical fault: {err}", file=sys.stderr)
        return 3
    except ExpertsDidNotLearn as err:
        print(f"stopped after the experts (kept in the checkpoints): {err} (--force)",
              file=sys.stderr)
        return 5
    except (ArtifactError, *more) as err:
        print(f"{artifact_prefix}: {err}", file=sys.stderr)
        return 4
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        return 130
    return 0
