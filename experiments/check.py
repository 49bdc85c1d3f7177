"""Does this machine reproduce the README? Reruns cheap headlines and compares, figure by figure.

    python -m experiments.check [--out runs/check] [--only navigation,hiv] [--headlines FILE]

Design notes: docs/design_notes/experiments.md#experimentscheckpy
"""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path
from typing import Any

from dpt_jax.artifacts import atomic_write_bytes, atomic_write_json
from experiments import aggregate, cli, headlines, machine, shutdown
from experiments.cli import CLIError

# domain -> how many of the headline's first seeds it reruns: cheap and still the headline.
PLAN: dict[str, int] = {"navigation": 3, "hiv": 1}


def rerun(
    domain: str, seeds: list[int], quick: bool, out: Path, progress: bool
) -> list[dict[str, Any]]:
    """The domain's experiment on its defaults (``quick``: ``--quick``'s) for ``seeds`` into
    ``out``: each seed's results.json."""
    from experiments import runner

    spec = importlib.import_module(f"experiments.{domain}").SPEC
    flags = (["--quick"] if quick else []) + ([] if progress else ["--no-progress"])
    return [runner.run_experiment(spec, ["--seed", str(seed), "--out", str(out / f"seed_{seed}"),
                                         *flags]) for seed in seeds]  # fmt: skip


def markdown(doc: dict[str, Any]) -> str:
    lines = [f"# Does this machine reproduce the README? ({doc['machine']['model']})", "",
             "| domain | figure | this machine (seeds) | README: mean [CI] over its seeds | "
             "where this many seeds should land | a shift it detects | lands there | "
             "inside the README's CI | the README machine's numbers |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for domain, rows in doc["domains"].items():
        for r in rows:
            seeds = ",".join(map(str, r["seeds"]))
            value = "-" if r["value"] is None else f"{r['value']:.3f}"
            pred = r.get("predicted")
            where = "-" if pred is None else f"[{pred['lo']:.3f}, {pred['hi']:.3f}]"
            shift = "-" if pred is None else f"> {(pred['hi'] - pred['lo']) / 2:.3f}"
            lines.append(
                f"| {domain} | {r['figure']} | {value} ({seeds}) | "
                f"{headlines.ci_text(r['readme'])} | {where} | {shift} | "
                f"{'yes' if r['inside'] else 'NO'} | "
                f"{'yes' if r.get('inside_ci') else 'no'} | "
                f"{'identical' if r['same_numbers'] else 'other numbers'} |"
            )
    outside = doc["outside"]
    lines += ["", f"{outside} figure(s) outside where this many seeds should land." if outside
              else "Every figure lands where this many seeds should land.",
              "Where they should land: the 95% prediction interval of a mean of this many seeds"
              " from the README's per-seed means"
              " (docs/results.md#navigation-over-nine-seeds-and-the-checks-verdict)."
              " A shift it detects: the interval's half-width; a machine whose figure moved by"
              " less lands inside and passes."]  # fmt: skip
    return "\n".join(lines) + "\n"


def run_check(args: argparse.Namespace) -> dict[str, Any]:
    head = headlines.load(args.headlines)
    if head is None:
        raise CLIError(f"{args.headlines} is missing or unreadable (a clone ships it)")
    domains = {}
    for domain in args.only:
        entry = head["domains"].get(domain)
        if entry is None:
            raise CLIError(f"--only: {domain} has no headline (have: {sorted(head['domains'])})")
        quick = next((q for q in (False, True) if entry["setting"] == default_setting(domain, q)),
                     None)  # fmt: skip
        if quick is None:
            raise CLIError(
                f"{args.headlines.name}: {domain}'s headline was measured on other settings than"
                " this clone's defaults (or --quick's); refresh it"
                " (python -m experiments.headlines)"
            )
        seeds = entry["seeds"][: PLAN[domain]]
        docs = rerun(domain, seeds, quick, args.out / domain, not args.no_progress)
        domains[domain] = headlines.compare(
            entry, docs, {p: e.scores for p, e in aggregate.aggregate(docs).parts.items()})
    doc = {
        "machine": machine.processor(),
        "readme_machine": {d: head["domains"][d].get("machine") for d in domains},
        "revision": head.get("revision"),
        "domains": domains,
        "outside": sum(not r["inside"] for rows in domains.values() for r in rows),
    }
    atomic_write_json(args.out / "check.json", doc)
    text = markdown(doc)
    atomic_write_bytes(args.out / "check.md", text.encode())
    print(text, flush=True)
    print(f"wrote {args.out / 'check.json'}, {args.out / 'check.md'}", flush=True)
    return doc


def _domains(text: str) -> list[str]:
    names = [t for t in text.split(",") if t]
    bad = [n for n in names if n not in PLAN]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"choose from {','.join(PLAN)}, got {text!r}")
    return names


def main(argv: list[str] | None = None) -> int:
    p = cli.parser("python -m experiments.check", __doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("runs/check"),
                   help="output directory (default runs/check)")
    p.add_argument("--only", type=_domains, default=list(PLAN),
                   help=f"comma-separated domains to check (default {','.join(PLAN)})")  # fmt: skip
    p.add_argument("--headlines", type=Path, default=headlines.PATH,
                   help="the headlines to check against (default the README's, "
                   "experiments/headlines.json; python -m experiments.headlines writes one)")
    cli.add_progress(p)
    outcome: dict[str, Any] = {}

    def go() -> None:
        outcome.update(run_check(p.parse_args(argv)))

    status = cli.exit_status(go)
    return status if status else int(outcome.get("outside", 0) > 0)



def default_setting(domain: str, quick: bool = False) -> str:
    """:func:`experiments.headlines.setting_key` of ``python -m experiments.<domain>`` on its
    defaults (``quick``: with ``--quick``), without running it."""
    from dpt_jax.artifacts import config_document
    from experiments import runner

    spec = importlib.import_module(f"experiments.{domain}").SPEC
    args, _ = runner.parse_args(spec, ["--quick"] if quick else [])
    built = runner.build_domain(spec, args, None, None)
    panel = runner.panel_domain(spec, args)
    return headlines.setting_key_of({
        "domain": spec.name,
        "config": json.loads(json.dumps(config_document(args.config))),
        "train": list(built.train_names),
        "test": list(built.test_names),
        "panel": None if panel is None else list(panel.test_names),
        "quick": quick,
    })

if __name__ == "__main__":
    shutdown.run_cli(main)
