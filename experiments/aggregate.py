"""Scores over several pipeline seeds: one table and JSON over seeds x instances.

    python -m experiments.aggregate runs/hiv_s0 runs/hiv_s1 runs/hiv_s2 [--out DIR]

Design notes: docs/design_notes/experiments.md#experimentsaggregatepy
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dpt_jax.artifacts import atomic_write_bytes, atomic_write_json
from dpt_jax.transfer import scores
from dpt_jax.transfer.score_types import (
    PairedDifference,
    Score,
    ScoreSet,
    from_json,
    scores_of,
    to_json,
)
from experiments import shutdown
from experiments.cli import CLIError
from experiments.document import check_results_format

PARTS = ("default", "panel")
"""The test sets of a run: its default instances and, where it has one, its panel."""


class AggregateError(ValueError):
    """The run directories cannot be aggregated (missing, or not the same experiment)."""


def load(dirs: list[Path]) -> list[dict[str, Any]]:
    """Each directory's results.json; raises AggregateError naming the bad one (a CLIError if
    one is of another format: :func:`experiments.document.check_results_format`)."""
    docs = []
    for d in dirs:
        path = Path(d) / "results.json"
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError as err:
            raise AggregateError(f"{path} does not exist (run the experiment there first)") from err
        except json.JSONDecodeError as err:
            raise AggregateError(f"{path} is not valid JSON ({err})") from err
        check_results_format(doc, path)
        docs.append(doc)
    return docs


def _part(doc: dict[str, Any], part: str) -> dict[str, Any] | None:
    return doc if part == "default" else doc.get("panel")


def _setting(doc: dict[str, Any]) -> dict[str, Any]:
    """What the seeds of one experiment share: its settings as dotted leaves."""
    out: dict[str, Any] = {"domain": doc.get("domain"), "quick": bool(doc.get("quick")),
                           "train instances": doc.get("train_instances")}  # fmt: skip

    def leaves(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                leaves(f"{prefix}.{k}", v)
        else:
            out[prefix] = value

    leaves("config", doc.get("config", {}))
    return out


def _differences(docs: list[dict[str, Any]], names: Sequence[Any] | None) -> str | None:
    """One line naming the settings in which a run differs from the first, or None."""
    label = [str(n) for n in names] if names else [f"run {i + 1}" for i in range(len(docs))]
    first = _setting(docs[0])
    for name, doc in zip(label[1:], docs[1:], strict=True):
        mine = _setting(doc)
        keys = [k for k in {**first, **mine} if first.get(k) != mine.get(k)]
        if keys:
            shown = ", ".join(f"{k} ({_short(first.get(k))} / {_short(mine.get(k))})"
                              for k in keys[:3])  # fmt: skip
            more = f" and {len(keys) - 3} more" if len(keys) > 3 else ""
            return (f"{label[0]} and {name} are not seeds of one experiment: they differ in "
                    f"{shown}{more}")  # fmt: skip
    return None


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclasses.dataclass(frozen=True)
class AggregatePart:
    """One test set over the seeds."""

    test_instances: tuple[str, ...]
    test_seed: int | None
    scores: ScoreSet
    """Each scored method's and the oracle's score over seeds x instances x runs (each seed's
    R_best and R_random), and DPT's paired differences per (seed, instance)."""
    oracle_ratio: Mapping[str, float | None]
    """Each scored method's oracle-ratio score, the mean of the seeds'."""
    diagnostics: Mapping[str, float | None]
    """The transfer gap's summary, the mean of the seeds'."""
    oracle_within_5pct: int
    """(seed, instance) pairs where the oracle is within 5% of R_best, of ``oracle_defined``."""
    oracle_defined: int


@dataclasses.dataclass(frozen=True)
class Aggregate:
    """aggregate.json: the scores of several seeds' runs of one experiment."""

    domain: str
    seeds: tuple[int, ...]
    runs: tuple[str, ...] | None
    quick: bool
    parts: Mapping[str, AggregatePart]
    """By test set (:data:`PARTS`)."""


def aggregate(docs: list[dict[str, Any]], names: list[str] | None = None) -> Aggregate:
    """The aggregate of several seeds' results (see the module's design notes)."""
    if not docs:
        raise AggregateError("nothing to aggregate")
    differs = _differences(docs, names)
    if differs:
        raise AggregateError(differs)
    seeds = [d["seed"] for d in docs]
    if len(set(seeds)) != len(seeds):
        raise AggregateError(f"the same seed appears twice: {seeds}")
    parts = {}
    for part in PARTS:
        sets = [_part(d, part) for d in docs]
        if any(s is None for s in sets):
            continue
        inst = [[t["name"] for t in s["test_instances"]] for s in sets]
        if any(i != inst[0] for i in inst):
            raise AggregateError(f"{part}: the runs were not on the same test instances")
        sc = [scores_of(s) for s in sets]
        # a method every seed scored (results of an older revision have no robust row)
        scored = [m for m in sc[0].methods if m != "oracle" and all(m in s.methods for s in sc)]
        refs = [[[np.nan if v is None else v for v in getattr(s, r)] for s in sc]
                for r in ("r_random", "r_best")]
        parts[part] = AggregatePart(
            test_instances=tuple(inst[0]),
            test_seed=sets[0].get("test_seed", docs[0].get("test_seed")),
            scores=scores.score(
                {m: np.asarray([s["methods"][m]["returns"] for s in sets], float)
                 for m in (*scored, "oracle")},
                *refs, pairs=[("DPT", m) for m in scored if m != "DPT"],
                resample_instances=not sc[0].ci.instances_fixed,
            ),
            oracle_ratio={m: _mean_or_none([s.oracle_ratio[m].mean for s in sc]) for m in scored},
            diagnostics={k: _mean_or_none([s["transfer_gap"]["summary"][k] for s in sets])
                         for k in ("held_at_mean", "held_at_best_latent", "best_expert")},
            oracle_within_5pct=sum(s.oracle_check.within_5pct for s in sc),
            oracle_defined=sum(s.oracle_check.defined for s in sc),
        )
    return Aggregate(domain=docs[0]["domain"], seeds=tuple(seeds),
                     runs=tuple(str(n) for n in names) if names else None,
                     quick=any(d.get("quick") for d in docs), parts=parts)  # fmt: skip


def read(path: Path) -> Aggregate:
    """An aggregate.json (:func:`write`'s)."""
    return from_json(Aggregate, json.loads(Path(path).read_text()))


def _mean_or_none(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _ci(e: Score | PairedDifference, cells: int = 0) -> str:
    """``mean [lo, hi]``, and how many of the ``cells`` (seed, instance) cells the mean leaves
    out, if any."""
    text = "-" if e.mean is None else f"{e.mean:.3f} [{e.lo:.3f}, {e.hi:.3f}]"
    if getattr(e, "undefined_cells", 0):
        text += (
            f" ({e.undefined_cells} of {cells} seed x instance cells undefined: "
            "nothing beat random or no finite return)"
        )
    return text


def markdown(agg: Aggregate) -> str:
    """aggregate.md: per test set, each method's mean with its interval, and the comparisons."""
    lines = [
        f"# {agg.domain}: scores over seeds {', '.join(map(str, agg.seeds))}"
        + (" (--quick budgets)" if agg.quick else ""),
        "",
        "Score = (R - R_random) / (R_best - R_random), R_best the best mean return of any policy "
        "evaluated on the instance in that seed's run. Mean over seeds x instances x runs with a "
        "95% bootstrap interval; differences are paired per (seed, instance).",
    ]
    for part, e in agg.parts.items():
        seeds_hdr = " | ".join(f"seed {s}" for s in agg.seeds)
        cells = len(agg.seeds) * len(e.test_instances)
        lines += [
            "",
            f"## {'default test instances' if part == 'default' else 'panel'} "
            f"({len(e.test_instances)} instances; intervals over {e.scores.ci.over})",
            "",
            f"| method | score [95% CI] | {seeds_hdr} | oracle-ratio score (mean of seeds) |",
            "|---|---|" + "---|" * len(agg.seeds) + "---|",
        ]
        for m, v in e.scores.methods.items():
            per = " | ".join("-" if x is None else f"{x:.3f}" for x in v.per_seed)
            ratio = e.oracle_ratio.get(m)
            lines.append(
                f"| {m} | {_ci(v, cells)} | {per} | {'-' if ratio is None else f'{ratio:.3f}'} |"
            )
        lines += ["", "| comparison | mean difference [95% CI] | instances won / lost |",
                  "|---|---|---|"]
        for name, d in e.scores.paired.items():
            lines.append(f"| {name} | {_ci(d)} | {d.wins} / {d.losses} |")
        diag = e.diagnostics
        fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
        lines += [
            "",
            f"Diagnostics (mean of seeds): pi at the mean latent {fmt(diag['held_at_mean'])}, "
            f"pi at the best training latent {fmt(diag['held_at_best_latent'])}, best training "
            f"expert {fmt(diag['best_expert'])}. Oracle within 5% of R_best on "
            f"{e.oracle_within_5pct} of {e.oracle_defined} (seed, instance) pairs.",
        ]
    return "\n".join(lines) + "\n"


def write(out: Path, dirs: list[Path]) -> dict[str, Any]:
    """Aggregate ``dirs`` into ``out/aggregate.json`` and ``out/aggregate.md``; prints the table
    and returns aggregate.json's content."""
    agg = aggregate(load(dirs), names=dirs)
    out = Path(out)
    doc = to_json(agg)
    atomic_write_json(out / "aggregate.json", doc)
    text = markdown(agg)
    atomic_write_bytes(out / "aggregate.md", text.encode())
    print(text, flush=True)
    print(f"wrote {out / 'aggregate.json'}, {out / 'aggregate.md'}", flush=True)
    return doc


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (errors: one line on stderr, status 2)."""
    p = argparse.ArgumentParser(
        prog="python -m experiments.aggregate",
        description="Aggregate the scores of several seeds' run directories.",
    )
    p.add_argument("dirs", type=Path, nargs="+", help="run directories (each with results.json)")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: parent)")
    args = p.parse_args(argv)
    try:
        write(args.out or args.dirs[0].parent, args.dirs)
    except (AggregateError, CLIError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    shutdown.run_cli(main)
