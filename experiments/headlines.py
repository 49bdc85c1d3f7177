"""The README's headline figures, over pipeline seeds, as data: ``experiments/headlines.json``.

    python -m experiments.headlines runs/seeds_hiv runs/seeds_acrobot runs/seeds_navigation

Design notes: docs/design_notes/experiments.md#experimentsheadlinespy
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from dpt_jax.artifacts import atomic_write_json
from dpt_jax.transfer.score_types import PanelScores, ScoreSet, scores_of
from experiments import aggregate, machine, shutdown
from experiments.cli import CLIError

PATH = Path(__file__).with_name("headlines.json")


SAME_DIGITS = 1e-9  # "the README machine's number": equal up to JSON's float printing


def setting_key_of(ident: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def setting_key(doc: dict[str, Any]) -> str:
    """What makes two runs' figures comparable, the seed apart: the budgets, the training and
    test instances, and whether the budgets were capped (of a results.json document)."""
    return setting_key_of({
        "domain": doc["domain"],
        "config": doc["config"],
        "train": doc["train_instances"],
        "test": [t["name"] for t in doc["test_instances"]],
        "panel": [t["name"] for t in doc["panel"]["test_instances"]] if doc.get("panel") else None,
        "quick": bool(doc.get("quick")),
    })


def _entry(sc: PanelScores | ScoreSet, name: str) -> Any:
    """Figure ``name`` of some scores: a paired difference, or a method's score."""
    return sc.paired[name] if name in sc.paired else sc.methods[name]


def _figures(part: aggregate.AggregatePart, seed_parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Each scored method's score and DPT's paired differences over the seeds, with the seeds'."""
    out = {}
    seed_scores = [scores_of(s) for s in seed_parts]
    for name in [*(m for m in part.scores.methods if m != "oracle"), *part.scores.paired]:
        e = _entry(part.scores, name)
        out[name] = {"mean": e.mean, "lo": e.lo, "hi": e.hi,
                     "per_seed": [_entry(sc, name).mean for sc in seed_scores]}
        if name in part.scores.paired:
            out[name].update(wins=e.wins, losses=e.losses)
    return out


def domain_entry(run_dir: Path) -> dict[str, Any]:
    """One ``--seeds`` directory's headline entry (with its ``domain``)."""
    agg = aggregate.read(run_dir / "aggregate.json")
    docs = aggregate.load([run_dir / f"seed_{s}" for s in agg.seeds])
    keys = {setting_key(d) for d in docs}
    if len(keys) != 1:
        raise aggregate.AggregateError(f"{run_dir}: the seeds ran other settings")
    parts = {}
    for part, e in agg.parts.items():
        seed_parts = [aggregate._part(d, part) for d in docs]
        parts[part] = {
            "instances": len(e.test_instances),
            "runs": len(seed_parts[0]["methods"]["DPT"]["returns"][0]),
            "ci_over": e.scores.ci.over,
            "figures": _figures(e, seed_parts),
        }
    first = docs[0]
    return {
        "domain": agg.domain,
        "seeds": list(agg.seeds),
        "setting": keys.pop(),
        "command": f"python -m experiments.{agg.domain} --seeds "
        + ",".join(map(str, agg.seeds)),
        "revision": machine.git_state()["revision"],
        "versions": first.get("versions"),
        "machine": first.get("machine"),
        "parts": parts,
    }


def build(dirs: list[Path], keep: dict[str, Any] | None = None) -> dict[str, Any]:
    """The headlines document of several domains' ``--seeds`` directories; the domains of
    ``keep`` (an earlier document) that ``dirs`` do not cover stay as they were."""
    entries = {e.pop("domain"): e for e in (domain_entry(Path(d)) for d in dirs)}
    kept = {d: e for d, e in (keep or {}).get("domains", {}).items() if d not in entries}
    return {"revision": machine.git_state()["revision"], "domains": {**kept, **entries}}


def load(path: Path = PATH) -> dict[str, Any] | None:
    """The shipped headlines (None if absent or unreadable)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None


def ci_text(f: dict[str, Any]) -> str:
    return f"{f['mean']:.3f} [{f['lo']:.3f}, {f['hi']:.3f}]"


# Two-sided 95% Student-t quantiles t(0.975, df) for df = 1..30; beyond, the normal's 1.960.
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def prediction_interval(per_seed: list[float | None], k: int) -> dict[str, float] | None:
    """Where the mean of ``k`` new pipeline seeds should land 95% of the time if they follow the
    law of ``per_seed`` (the headline's seed means): ``m ± t(n-1)·s·sqrt(1/k + 1/n)``, the
    normal-theory prediction interval; None under two seeds."""
    xs = [float(x) for x in per_seed if x is not None]
    n = len(xs)
    if n < 2 or k < 1:
        return None
    mean = sum(xs) / n
    sd = (sum((x - mean) ** 2 for x in xs) / (n - 1)) ** 0.5
    t = T975[n - 2] if n - 1 <= len(T975) else 1.960
    half = t * sd * (1.0 / k + 1.0 / n) ** 0.5
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "k": k}


def seed_rows(doc: dict[str, Any], headlines: dict[str, Any] | None) -> list[dict] | None:
    """A single-seed run's figures (results.json ``doc``) against where one new seed's should
    land, figure by figure: the rows of :func:`compare` (``value``,
    ``predicted``, ``inside``) with this seed as the new one. None when the headlines have no
    entry for its domain, or one of another setting."""
    entry = (headlines or {}).get("domains", {}).get(doc["domain"])
    if entry is None or entry["setting"] != setting_key(doc):
        return None
    parts = {p: aggregate._part(doc, p) for p in entry["parts"]}
    return compare(entry, [doc], {p: scores_of(part) for p, part in parts.items() if part})


def _verdict(r: dict[str, Any]) -> tuple[str, str, str]:
    """(this seed's figure, the prediction interval, inside / outside) as text."""
    value = "-" if r["value"] is None else f"{r['value']:.3f}"
    pred = r["predicted"]
    where = "-" if pred is None else f"[{pred['lo']:.3f}, {pred['hi']:.3f}]"
    return value, where, "inside" if r["inside"] else "outside"


def _seed_head(doc: dict[str, Any]) -> str:
    return f"One pipeline seed ({doc['seed']}): the training's own variance is not in these CIs."


def _comparison(doc: dict[str, Any], headlines: dict[str, Any] | None, end: str) -> Any:
    """The comparison's head lines and :func:`seed_rows` with their :func:`_verdict` (None
    without rows)."""
    rows = seed_rows(doc, headlines)
    if rows is None:
        return None
    seeds = ", ".join(map(str, headlines["domains"][doc["domain"]]["seeds"]))
    against = (f"Against the README's seeds {seeds}: where one new seed's mean should land 95% of "
               f"the time (the prediction interval of python -m experiments.check){end}")
    return [_seed_head(doc), against], [(r, *_verdict(r)) for r in rows]


def seed_note(doc: dict[str, Any], headlines: dict[str, Any] | None) -> str:
    """The console's lines under a single-seed run: one seed, and each of its figures inside or
    outside the README's 95% prediction interval for one new seed (:func:`seed_rows`)."""
    found = _comparison(doc, headlines, ":")
    if found is None:
        return _seed_head(doc) + " Run --seeds 0,1,2 for intervals over seeds."
    lines, rows = found
    width = max(len(r["figure"]) for r, *_ in rows)
    for r, value, where, verdict in rows:
        lines.append(f"  {r['figure']:<{width}}  {value:>6}  {verdict:<7} {where}")
    return "\n".join(lines)


def seed_lines(doc: dict[str, Any], headlines: dict[str, Any] | None) -> list[str]:
    """table.md's section of the same comparison (:func:`seed_note`)."""
    found = _comparison(doc, headlines, ".")
    title = ["## This seed against the README's seeds", ""]
    if found is None:
        return [*title, _seed_head(doc) + " The README's headlines are of another "
                "setting; run --seeds 0,1,2 for intervals over seeds."]  # fmt: skip
    head, rows = found
    lines = [
        *title, *head, "",
        "| figure | this seed | README: mean over its seeds | one new seed's 95% prediction "
        "interval | |", "|---|---|---|---|---|",
    ]  # fmt: skip
    for r, value, where, verdict in rows:
        lines.append(f"| {r['figure']} | {value} | {r['readme']['mean']:.3f} | {where} | "
                     f"{verdict} |")  # fmt: skip
    return lines


LABELS = {"hiv": "HIV", "acrobot": "Acrobot", "navigation": "navigation"}
COLUMNS = ("DPT", "PCA", "HiP-MDP", "DPT - PCA", "DPT - HiP-MDP")


def _minus(text: str) -> str:
    return re.sub(r"(?<![\w.])-(?=\d)", "−", text)


def _cell(f: dict[str, Any]) -> str:
    text = ci_text(f)
    if "wins" in f:
        text = f"{f['mean']:+.3f}" + text[text.index(" ["):] + f" ({f['wins']} / {f['losses']})"
    return _minus(text + "<br>" + " · ".join(f"{v:.3f}" for v in f["per_seed"]))


def markdown(doc: dict[str, Any]) -> str:
    """The README's results table: each figure's mean [95% CI over seeds x instances] (paired
    differences: instances won / lost, averaged over seeds), and under it the per-seed means."""
    lines = ["| test set | " + " | ".join(c.replace(" - ", " − ") for c in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]  # fmt: skip
    for domain, entry in doc["domains"].items():
        seeds = ", ".join(map(str, entry["seeds"]))
        for part, e in entry["parts"].items():
            what = "default set" if part == "default" else "panel"
            label = (f"{LABELS.get(domain, domain)} {what}: {e['instances']} instances × "
                     f"{e['runs']} run{'s' * (e['runs'] != 1)} (seeds {seeds})")  # fmt: skip
            cells = [_cell(e["figures"][c]) for c in COLUMNS]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (errors: one line on stderr, status 2)."""
    p = argparse.ArgumentParser(prog="python -m experiments.headlines",
                                description="Write headlines.json from --seeds run directories.")
    p.add_argument("dirs", type=Path, nargs="+", help="--seeds run directories")
    p.add_argument("--out", type=Path, default=PATH, help=f"output (default {PATH.name})")
    p.add_argument("--update", action="store_true",
                   help="keep --out's other domains: refresh only these dirs' domains")
    args = p.parse_args(argv)
    try:
        keep = None
        if args.update:
            keep = load(args.out)
            if keep is None:
                raise OSError(f"--update: {args.out} is missing or unreadable")
        doc = build(args.dirs, keep)
    except (aggregate.AggregateError, CLIError, OSError, KeyError) as err:
        p.exit(2, f"error: {err}\n")
    atomic_write_json(args.out, doc)
    print(markdown(doc), flush=True)
    print(f"wrote {args.out}", flush=True)
    return 0



def compare(
    entry: dict[str, Any], docs: list[dict[str, Any]], scored: Mapping[str, ScoreSet | PanelScores]
) -> list[dict[str, Any]]:
    """Each figure of this machine's ``docs`` (results.json, one per seed) and their scores over
    the seeds by test set (``scored``: :func:`experiments.aggregate.aggregate`'s, or one seed's
    own) against the headline ``entry``."""
    seeds = [d["seed"] for d in docs]
    known = all(s in entry["seeds"] for s in seeds)  # else not the README machine's numbers
    index = [entry["seeds"].index(s) for s in seeds] if known else []
    rows = []
    for part, head in entry["parts"].items():
        if part not in scored:
            continue
        mine = scored[part]
        seed_scores = [scores_of(aggregate._part(d, part)) for d in docs]
        for name, ref in head["figures"].items():
            value = _entry(mine, name).mean
            mine_per = [_entry(sc, name).mean for sc in seed_scores]
            theirs = [ref["per_seed"][i] for i in index]
            predicted = prediction_interval(ref["per_seed"], len(docs))
            rows.append({
                "figure": f"{part}: {name}",
                "readme": ref,
                "seeds": seeds,
                "value": value,
                "predicted": predicted,
                "inside": value is not None and predicted is not None
                and predicted["lo"] <= value <= predicted["hi"],
                "inside_ci": value is not None and ref["lo"] <= value <= ref["hi"],
                "same_numbers": known and all(
                    a is not None and b is not None and abs(a - b) <= SAME_DIGITS
                    for a, b in zip(mine_per, theirs, strict=True)
                ),
            })
    return rows


if __name__ == "__main__":
    shutdown.run_cli(main)
