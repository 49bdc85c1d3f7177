"""A run's outputs: what identifies its report, the folder of its checkpoints, and the report itself
(results.json, table.md, the figures, the console summary)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dpt_jax.artifacts import StageCache, atomic_write_json, config_key
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.domain import Domain
from experiments import figures as figs
from experiments import headlines, report
from experiments.cli import CLIError

REPORT_FILES = ("results.json", "table.md")


def report_key(domain_name: str, config: TransferConfig, seed: int, quick: bool,
               domain: Domain, panel: Domain | None) -> str:
    """What identifies a report: another one in the same --out is not written over silently."""
    return config_key({
        "domain": domain_name, "config": config, "seed": seed, "quick": quick,
        "train": domain.train_params, "test": domain.test_params,
        "test_names": domain.test_names,
        "panel": None if panel is None else panel.test_params,
    })


def refuse_other_report(out: Path, key: str, replace: bool) -> None:
    """A CLIError when ``out`` holds the report of another configuration (unless ``replace``)."""
    path = out / "results.json"
    if replace or not path.exists():
        return
    try:
        old = json.loads(path.read_text()).get("report_key")
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        old = None
    if old != key:
        raise CLIError(
            f"--out: {out} holds the report of another configuration ({', '.join(REPORT_FILES)}"
            "); choose another --out, or pass --replace to write over it"
        )


def artifacts_dir(path: Path, seed: int) -> Path:
    """``--artifacts``' folder for ``seed``: ``DIR/seed_N/artifacts``, ``DIR/artifacts``, or
    ``DIR`` itself (an artifacts folder)."""
    for candidate in (path / f"seed_{seed}" / "artifacts", path / "artifacts"):
        if candidate.is_dir():
            return candidate
    return path


def source_cache(artifacts: Path | None, seed: int, log: Callable) -> Any:
    """The read-only cache of ``--artifacts`` (None without it)."""
    if artifacts is None:
        return None
    source = artifacts_dir(artifacts, seed)
    log(f"batch phase: read-only from {source}")
    return StageCache(source, mode="load", on_event=log)


def write_report(
    paper: dict[str, Any], out: Path, doc: dict[str, Any], log: Callable, one_seed: bool = True
) -> None:
    """results.json, table.md (with the domain's ``paper`` figures), the figures and the console
    summary of one run (``one_seed``: with the spread over seeds that the README's headlines
    measured)."""
    atomic_write_json(out / "results.json", doc)
    head = headlines.load() if one_seed else None
    report.write_table(out / "table.md", doc, paper, head)
    figures = figs.write_figures(out, doc)
    written = [out / "results.json", out / "table.md", *(out / f for f in figures)]
    log("wrote " + ", ".join(str(p) for p in written))
    print(report.summary(doc), flush=True)
    if one_seed:
        print(headlines.seed_note(doc, head), flush=True)
    for where, part in (("", doc), ("panel: ", doc.get("panel"))):
        for m in part["methods"] if part else ():
            if any(part["methods"][m]["faults"]):
                log(f"WARNING: {where}{m} hit numerical faults in some runs (see 'faults')")
