"""scaling.md (the curve as a table, then the cost per N), scaling_num_train.png (score against N
with 95% bands) and the console summary, all from scaling.json's document."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dpt_jax.transfer import methods
from dpt_jax.transfer.score_types import Interval, from_json
from dpt_jax.transfer.stages import BATCH_STAGES
from experiments import report as run_report
from experiments.figures import color

HINDSIGHT = (("pi_at_best_latent", "pi at the best training latent (hindsight)", "--", "d"),
             ("best_expert", "best training expert (hindsight)", ":", "v"))
"""The figure's reference series after the methods: (score, label, line style, marker)."""
MARKERS = ("o", "^", "s", "P", "*", "X", "h")
"""The methods' markers, in the registry's order."""
STAGE_LABELS = {"experts": "experts", "bnn": "BNN", "distill": "distill", "pca": "PCA",
                "robust": "robust"}


def _methods(doc: dict[str, Any]) -> list[str]:
    """The scored methods of the study, in the registry's order."""
    return [m for m in methods.REGISTRY if methods.REGISTRY[m].scored
            and m in doc["rows"][0]["scores"]]  # fmt: skip


def _interval(e: dict[str, Any] | None) -> Interval | None:
    """One of scaling.json's entries (a score or a paired difference) as its interval."""
    return None if e is None else from_json(Interval, e)


def _ci(e: dict[str, Any] | None) -> str:
    """``mean [lo, hi]`` of one of scaling.json's entries, or ``-``."""
    return run_report._ci(_interval(e))


def _seconds(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def _cost_row(row: dict[str, Any]) -> str:
    """One N's batch phase: each stage the mean over the seeds that trained it, their sum, and
    the peak memory (max over seeds)."""
    costs = list(row["cost"].values())
    stage = {}
    for s in BATCH_STAGES:
        trained = [c["stage_s"][s] for c in costs if c["stage_s"].get(s) is not None]
        stage[s] = float(np.mean(trained)) if trained else None
    total = None if None in stage.values() else sum(stage.values())  # resumed runs too
    peak = max(c["peak_rss_mb"] for c in costs)
    return (f"| {row['num_train']} | " + " | ".join(_seconds(stage[s]) for s in BATCH_STAGES)
            + f" | {_seconds(total)} | {peak / 1024:.1f} GiB |")


def write_table(path: Path, doc: dict[str, Any]) -> None:
    """scaling.md: the curve as a table, then the cost per N."""
    shown = _methods(doc)
    panel = doc["panel"]
    lines = [
        f"# {doc['domain']}: transfer against the number of training instances N",
        "",
        f"Panel: {panel['num_test']} instances drawn with test seed {panel['test_seed']} "
        f"({panel['role']}), {panel['runs']} run(s) each; pipeline seeds "
        f"{', '.join(map(str, doc['seeds']))}. Score against the best known policy of the "
        "study, mean [95% bootstrap CI over seeds, instances and runs]. Budgets: "
        f"{doc['budget_rule']}.",
        "",
        "| N | seeds | " + " | ".join(shown) + " | best training expert | pi at best latent | "
        "oracle | DPT - PCA | DPT - robust |",
        "|---|---|" + "---|" * (len(shown) + 5),
    ]
    for row in doc["rows"]:
        s = row["scores"]
        lines.append(
            f"| {row['num_train']} | {len(row['seeds'])} | "
            + " | ".join(_ci(s[m]) for m in shown)
            + f" | {_ci(s['best_expert'])} | {_ci(s['pi_at_best_latent'])} | "
            f"{_ci(s['oracle'])} | {_ci(row['paired'].get('DPT - PCA'))} | "
            f"{_ci(row['paired'].get('DPT - robust'))} |"
        )
    lines += [
        "",
        "Cost of the batch phase per N (each stage: the mean over seeds of the runs that trained "
        "it; the batch phase: their sum; peak resident memory of its process, max over seeds):",
        "",
        "| N | " + " | ".join(STAGE_LABELS[s] for s in BATCH_STAGES)
        + " | batch phase | peak memory |",
        "|---|" + "---|" * (len(BATCH_STAGES) + 2),
        *(_cost_row(row) for row in doc["rows"]),
    ]
    path.write_text("\n".join(lines) + "\n")


def write_figure(path: Path, doc: dict[str, Any]) -> None:
    """scaling_num_train.png: score against N with 95% CI bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = [row["num_train"] for row in doc["rows"]]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    series = [(m, m, methods.REGISTRY[m].line, MARKERS[i % len(MARKERS)])
              for i, m in enumerate(_methods(doc))]
    for key, label, style, marker in (*series, *HINDSIGHT):
        entries = [_interval(row["scores"].get(key)) for row in doc["rows"]]
        if any(e is None or e.mean is None for e in entries):
            continue
        ax.plot(ns, [e.mean for e in entries], style, marker=marker, label=label,
                color=color(key))
        ax.fill_between(ns, [e.lo for e in entries], [e.hi for e in entries],
                        color=color(key), alpha=0.15)
    ax.set_xscale("log", base=2)
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.set_xlabel("training instances N")
    ax.set_ylabel("score against the best known policy")
    panel = doc["panel"]
    ax.set_title(
        f"{doc['domain']}: {panel['num_test']} {panel['role']} instances, "
        f"seeds per N: {'/'.join(str(len(r['seeds'])) for r in doc['rows'])}, 95% CI"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary(doc: dict[str, Any]) -> str:
    """The console summary: one line per N."""
    lines = [f"{doc['domain']} scaling ({doc['panel']['role']} panel of "
             f"{doc['panel']['num_test']}, seeds {doc['seeds']}):"]
    for row in doc["rows"]:
        s = row["scores"]
        lines.append(
            f"  N={row['num_train']:>3} ({len(row['seeds'])} seed(s)): DPT {_ci(s['DPT'])}  "
            f"PCA {_ci(s['PCA'])}  robust {_ci(s.get('robust'))}  "
            + f"pi at best latent {_ci(s['pi_at_best_latent'])}  "
            f"best expert {_ci(s['best_expert'])}"
        )
    return "\n".join(lines)
