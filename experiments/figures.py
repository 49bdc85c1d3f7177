"""The figures of a run, drawn from its results.json, and the command that redraws them.

    python -m experiments.figures RUN_DIR [RUN_DIR ...] [--out DIR]

Design notes: docs/design_notes/experiments.md#experimentsfigurespy
"""

from __future__ import annotations

import argparse
import io
import json
import textwrap
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dpt_jax.artifacts import atomic_write_bytes
from dpt_jax.transfer import methods
from dpt_jax.transfer.score_types import PanelScores, scores_of
from experiments import cli
from experiments.cli import CLIError
from experiments.document import check_results_format
from experiments.report import table_order

REFERENCE_COLORS = {"pi_at_best_latent": "#8c564b", "best_expert": "#e377c2"}
"""The colours of the scaling study's hindsight series (a method's: its registry entry,
:data:`dpt_jax.transfer.methods.REGISTRY`)."""
_SPARE = ("#d62728", "#aec7e8", "#98df8a", "#c5b0d5", "#c49c94", "#f7b6d2", "#dbdb8d", "#9edae5")
"""Colours for a series without one, chosen by its name alone."""

FIGURE2 = "figure2_cumulative_reward.png"
PANEL = "panel_scores.png"
PATHS = "figure1_paths.png"
PANEL_FLOOR = -1.0
"""Panel scores below this are drawn at it (a score far below random would squash the rest)."""
COLUMNS = 5
"""At most this many instances' panels per row of Figure 2 and Figure 1 (more wrap)."""


def color(method: str) -> str:
    """``method``'s colour: its registry entry's or :data:`REFERENCE_COLORS`', else a spare
    colour fixed by the name's CRC-32."""
    entry = methods.REGISTRY.get(method)
    fixed = entry.color if entry is not None else REFERENCE_COLORS.get(method)
    return fixed or _SPARE[zlib.crc32(method.encode()) % len(_SPARE)]


def style(method: str) -> dict[str, str]:
    """Matplotlib keywords of ``method``'s line: its colour and line style."""
    entry = methods.REGISTRY.get(method)
    return {"color": color(method), "linestyle": entry.line if entry is not None else "-"}


def machine_text(m: dict[str, Any] | None) -> str:
    """The processor as ``experiments.machine.processor`` records it, in one phrase."""
    if not m:
        return "processor not recorded"
    parts = [str(m.get("model") or "unknown processor")]
    parts += [str(m["machine"])] if m.get("machine") else []
    parts += [f"{m['cores']} cores"] if m.get("cores") else []
    parts += [f"up to {m['isa'][-1]}"] if m.get("isa") else []
    parts += [f"XLA_FLAGS={m['xla_flags']}"] if m.get("xla_flags") else []
    return ", ".join(parts)


def caption(doc: dict[str, Any]) -> str:
    """``seed 0 · revision cd3affd · <processor>`` of a results document; the revision is left
    out where the run was outside a git checkout (null) and said unrecorded where the document
    predates it."""
    parts = [f"seed {doc['seed']}"]
    git = doc.get("git")
    if git is None:
        parts.append("revision not recorded")
    elif git.get("revision"):
        parts.append(f"revision {git['revision'][:7]}{'+dirty' if git.get('dirty') else ''}")
    parts.append(machine_text(doc.get("machine")))
    if doc.get("quick"):
        parts.append("--quick budgets: the scores mean nothing")
    return " · ".join(parts)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig: Any, doc: dict[str, Any], note: str | None = None) -> None:
    """The caption (and ``note`` above it) under the axes, and the layout around them."""
    width = int(fig.get_figwidth() * 17)  # characters of 7.5 pt text across the figure
    lines = [w for text in [note, caption(doc)] if text for w in textwrap.wrap(text, width)]
    fig.text(0.5, 0.005, "\n".join(lines), ha="center", va="bottom", fontsize=7.5)
    inches = 0.155 * len(lines) + 0.045  # the caption's height, whatever the figure's
    fig.tight_layout(rect=(0, inches / fig.get_figheight(), 1, 1))


def _grid(n: int, width: float, height: float) -> tuple[Any, list[Any]]:
    """A figure of ``n`` panels of ``width`` x ``height`` inches, at most :data:`COLUMNS` per
    row; returns it and its ``n`` axes (the row's spare cells hidden)."""
    cols = min(n, COLUMNS)
    rows = -(-n // cols)
    fig, grid = _pyplot().subplots(rows, cols, figsize=(width * cols, height * rows),
                                   squeeze=False)  # fmt: skip
    axes = list(grid.flat)
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def _save(fig: Any, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _curve_methods(doc: dict[str, Any]) -> list[str]:
    """The methods Figure 2 draws, in :func:`table_order`."""
    have = [m for m, e in doc["methods"].items() if "curves" in e]
    return table_order(have, [m for m in scores_of(doc).methods if m != "oracle"])


def curves_figure(doc: dict[str, Any]) -> Any:
    """Figure 2: cumulative raw reward through the first episode, the mean over runs, and a
    ±1 std band over runs on each instance with more than one run (one run: no band). HIV's
    symlog axis spans the lines; a band is cut where it leaves that span."""
    names = [t["name"] for t in doc["test_instances"]]
    fig, axes = _grid(len(names), 5, 4.4)
    runs = [len(doc["methods"]["DPT"]["returns"][i]) for i in range(len(names))]
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        lines = []
        for m in _curve_methods(doc):
            e = doc["methods"][m]
            mean = np.asarray(e["curves"][i], dtype=float)
            lines.append(mean)
            x = np.arange(1, mean.size + 1)
            ax.plot(x, mean, label=m, **style(m))
            if runs[i] > 1:
                std = np.asarray(e["curves_std"][i], dtype=float)
                ax.fill_between(x, mean - std, mean + std, color=color(m), alpha=0.15, lw=0)
        ax.set_title(f"{doc['domain']}: {name}")
        ax.set_xlabel("step of the first episode")
        ax.set_ylabel("cumulative raw reward")
        if doc["domain"] == "hiv":  # returns from ~1e5 to ~1e10: the lines set the axis
            ax.set_yscale("symlog")
            ax.set_ylim(*_span(np.concatenate(lines)))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if all(r == 1 for r in runs):
        note = "lines: the one run of the first episode per instance (one run: no band)"
    else:
        count = "/".join(sorted({str(r) for r in runs}))
        note = f"lines: mean over {count} runs of the first episode; bands: ±1 std over runs"
        if 1 in runs:
            note += " (no band where an instance has one run)"
    _finish(fig, doc, note)
    return fig


def _span(values: np.ndarray) -> tuple[float, float]:
    """Log-axis y limits of the lines ``values`` with a margin (multiplicative where they are
    positive), so a band reaching below zero does not bring the negative decades in."""
    values = values[np.isfinite(values)]
    lo, hi = (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)
    if lo > 0:
        return lo / 1.5, hi * 1.5
    pad = 0.05 * (hi - lo) or 0.05 * max(abs(hi), 1.0)
    return lo - pad, hi + pad


def _panel_series(sc: PanelScores) -> dict[str, list[float]]:
    """Each scored method's defined panel scores (of the panel's scores ``sc``), ascending."""
    return {m: sorted(v for v in e.per_instance if v is not None) for m, e in sc.methods.items()}


def panel_figure(doc: dict[str, Any]) -> Any:
    """The panel's per-instance scores: each method's instances sorted by its own score (rank 1
    the worst), so two methods' curves compare their whole spread, not one instance's."""
    plt = _pyplot()
    panel = doc["panel"]
    n = len(panel["test_instances"])
    runs = len(panel["methods"]["DPT"]["returns"][0])
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    sc = scores_of(panel)
    series = _panel_series(sc)
    floor = min([0.0, *(v for vals in series.values() for v in vals)])
    floor = max(floor, PANEL_FLOOR)
    clipped = 0
    for m, vals in series.items():
        if not vals:
            continue
        arr = np.asarray(vals)
        clipped += int((arr < PANEL_FLOOR).sum())
        mean = sc.methods[m].mean
        label = m if mean is None else f"{m} (mean {mean:.2f})"
        if len(vals) < n:
            label += f", {n - len(vals)} undefined"
        x = np.arange(1, arr.size + 1)
        ax.plot(x, np.maximum(arr, PANEL_FLOOR), marker="o", ms=3.5, label=label, **style(m))
        low = arr < PANEL_FLOOR
        if low.any():  # drawn at the floor: a downward marker says it is below
            ax.plot(x[low], np.full(low.sum(), PANEL_FLOOR), "v", ms=7, color=color(m))
    ax.axhline(1.0, color="0.4", lw=0.8, ls="--")
    ax.axhline(0.0, color="0.4", lw=0.8, ls=":")
    ax.text(1, 1.0, " best known policy", va="bottom", fontsize=7, color="0.3")
    ax.text(1, 0.0, " random", va="bottom", fontsize=7, color="0.3")
    ax.set_ylim(floor - 0.05, 1.08)
    ax.set_xlim(0.5, n + 0.5)
    ax.set_xticks(range(1, n + 1, max(1, n // 10)))
    ax.set_xlabel(f"instance rank within each method (1: its worst of {n})")
    ax.set_ylabel("score against the best known policy")
    ax.set_title(f"{doc['domain']}: panel of {n} instances (test seed {panel.get('test_seed')}), "
                 f"{runs} run(s) each", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    note = "each method's per-instance scores, sorted"
    if clipped:
        note += f"; {clipped} score(s) below {PANEL_FLOOR:g} drawn at {PANEL_FLOOR:g} (▼)"
    _finish(fig, doc, note)
    return fig


PATH_LABELS = {"DPT": "DPT", "HiP-MDP": "HiP-MDP", "oracle": "model-free DDQN"}


def paths_figure(doc: dict[str, Any]) -> Any:
    """Figure 1 (navigation): the first-run paths of DPT, HiP-MDP and the model-free DDQN."""
    plt = _pyplot()
    names = [t["name"] for t in doc["test_instances"]]
    fig, axes = _grid(len(names), 4.5, 5.8)
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        ax.add_patch(plt.Rectangle((0, 0), 2, 2, color="#e6c200", alpha=0.2, label="goal"))
        theta = doc["test_instances"][i]["params"].get("theta", 0)
        if int(theta) == 0:
            ax.plot([0, 2], [0, 0], color="k", lw=3, label="wall")
        else:
            ax.plot([0, 0], [0, 2], color="k", lw=3, label="wall")
        for m, label in PATH_LABELS.items():
            path = doc["methods"].get(m, {}).get("paths", [None] * len(names))[i]
            if path:
                xy = np.asarray(path)
                ret = doc["methods"][m]["returns"][i][0]
                ax.plot(xy[:, 0], xy[:, 1], marker=".", ms=3, label=f"{label} ({ret:.0f})",
                        **style(m))
        ax.set_xlim(-2, 2)
        ax.set_ylim(-2, 2)
        ax.set_aspect("equal")
        ax.set_title(f"{name}")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    _finish(fig, doc, "each method's first run (its return in brackets)")
    return fig


DOMAIN_FIGURES: dict[str, tuple[tuple[str, Callable[[dict[str, Any]], Any]], ...]] = {
    "navigation": ((PATHS, paths_figure),),
}
"""A domain's own figures beside Figure 2 and the panel's: ``(file name, figure)``."""


def figures_for(doc: dict[str, Any]) -> list[tuple[str, Callable[[dict[str, Any]], Any]]]:
    """The ``(file name, figure function)`` pairs a run of ``doc`` writes."""
    out = [(FIGURE2, curves_figure)]
    if doc.get("panel"):
        out.append((PANEL, panel_figure))
    return out + list(DOMAIN_FIGURES.get(doc["domain"], ()))


def write_figures(out: Path, doc: dict[str, Any]) -> list[str]:
    """Every figure of the run ``doc`` into ``out``; returns their file names."""
    names = []
    for name, make in figures_for(doc):
        _save(make(doc), Path(out) / name)
        names.append(name)
    return names


REQUIRED = ("domain", "seed", "test_instances", "methods", "scores", "machine")
"""What the figures read; a results.json without one is of an older format."""


def _numbers_per_instance(value: Any, n: int) -> bool:
    """Whether ``value`` is ``n`` equal-length lists of numbers (per instance: runs or steps)."""
    if not isinstance(value, list) or len(value) != n:
        return False
    try:
        return np.asarray(value, dtype=float).ndim == 2
    except (TypeError, ValueError):
        return False


def check_format(doc: Any) -> None:
    """A ValueError naming what an older (or foreign) results document lacks."""
    if not isinstance(doc, dict):
        raise ValueError("not a results document (a JSON object)")
    missing = [k for k in REQUIRED if k not in doc]
    if missing:
        raise ValueError(f"an older format (no {', '.join(map(repr, missing))})")
    for part, where in ((doc, ""), (doc.get("panel"), "panel ")):
        for m, e in (part or {}).get("methods", {}).items():
            lacks = [k for k in ("returns", "curves", "curves_std") if k not in e]
            if lacks:
                raise ValueError(f"an older format ({where}{m} has no {', '.join(lacks)})")
            n = len(part.get("test_instances", ()))
            for key in ("returns", "curves", "curves_std"):
                if not _numbers_per_instance(e[key], n):
                    raise ValueError(f"{where}{m}'s {key!r} is not a list of numbers for each "
                                     f"of the {n} test instances")  # fmt: skip
        if part is not None:
            try:
                scores_of(part)
            except KeyError as err:
                raise ValueError(f"an older format ({where}scores: no {err})") from None
            except (TypeError, ValueError) as err:
                raise ValueError(f"unreadable {where}scores ({err})") from None
    if "DPT" not in doc["methods"]:
        raise ValueError("no DPT results")


def load_run(run_dir: Path) -> dict[str, Any]:
    """``run_dir``'s results.json, checked; a CLIError of one line if missing or older."""
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        hint = ""
        if any(Path(run_dir).glob("seed_*/results.json")):
            hint = " (a --seeds directory: give its seed_N directories)"
        raise CLIError(f"{path}: no such file: not a finished run{hint}")
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CLIError(f"{path}: unreadable ({err})") from err
    check_results_format(doc, path)
    try:
        check_format(doc)
    except ValueError as err:
        raise CLIError(f"{path}: {err}; rerun the run with this revision") from err
    return doc


def output_dirs(run_dirs: list[Path], out: Path | None) -> list[Path]:
    """Where each run's figures go: beside its results.json; ``out`` for one run; with several,
    ``out/<run directory's name>`` (a CLIError if two runs share a name)."""
    if out is None:
        return list(run_dirs)
    if len(run_dirs) == 1:
        return [out]
    names = [Path(d).resolve().name for d in run_dirs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise CLIError(f"--out: runs share the directory name {dup[0]!r}; give them one by one")
    return [out / n for n in names]


def draw(run_dirs: list[Path], out: Path | None) -> list[Path]:
    """Every run's figures (all runs checked before any is drawn); returns the files written."""
    docs = [load_run(d) for d in run_dirs]
    written = []
    for doc, where in zip(docs, output_dirs(run_dirs, out), strict=True):
        where.mkdir(parents=True, exist_ok=True)
        written += [where / name for name in write_figures(where, doc)]
    return written


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (errors: one line on stderr, status 2)."""
    p = argparse.ArgumentParser(
        prog="python -m experiments.figures",
        description="Draw the figures of finished runs from their results.json.",
    )
    p.add_argument("dirs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="run directories (each with results.json)")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default: each run's own; with several runs, one "
                   "subdirectory per run)")
    args = p.parse_args(argv)

    def run() -> None:
        for path in draw(args.dirs, args.out):
            print(f"wrote {path}", flush=True)

    return cli.exit_status(run)


if __name__ == "__main__":
    from experiments import shutdown

    shutdown.run_cli(main)
