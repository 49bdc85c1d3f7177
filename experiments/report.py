"""Reports of an experiment: Table 1 in markdown and a console summary (the figures:
``experiments.figures``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dpt_jax.artifacts import atomic_write_bytes
from dpt_jax.transfer.score_types import (
    Interval,
    MethodScore,
    PairedDifference,
    PanelScores,
    scores_of,
)


def table_order(names: list[str], scored: list[str]) -> list[str]:
    """The order of the report's rows and of Figure 2's lines: the scored methods with DPT last
    (the paper's Table 1; DPT drawn on top), then the others (the oracle, random)."""
    first = [m for m in scored if m != "DPT"] + [m for m in scored if m == "DPT"]
    return [m for m in first if m in names] + [m for m in names if m not in first]


def _rows(doc: dict[str, Any], sc: PanelScores) -> list[str]:
    """Every method this run played, in :func:`table_order`."""
    return table_order(list(doc["methods"]), [m for m in sc.methods if m != "oracle"])

# The paper's Table 1 times (5 runs, first episode of a new instance; their hardware), per domain:
# the paper gives them for HIV only. A spec's ``paper["times"]`` takes precedence over this.
PAPER_TIME_S = {"hiv": {"PCA": "17-181", "HiP-MDP": "1.0e4-1.9e4", "DPT": "1.1e3-1.2e3"}}


def paper_columns(domain: str, paper: dict[str, Any]) -> dict[str, dict[str, str]]:
    """The paper's figures that table.md shows for ``domain``: ``{"times": ..., "returns": ...}``,
    each present only where the paper has it (a family not in the paper gets neither)."""
    times = paper.get("times", PAPER_TIME_S.get(domain))
    cols = {"times": times, "returns": paper.get("returns")}
    return {k: v for k, v in cols.items() if v}


Entry = MethodScore | PairedDifference
"""A score entry with an interval and per-instance values: a method's, or a paired difference."""


def _ci(e: Entry | Interval | None) -> str:
    """``mean [lo, hi]`` of a bootstrap entry, or ``-``."""
    if e is None or e.mean is None:
        return "-"
    return f"{e.mean:.3f} [{e.lo:.3f}, {e.hi:.3f}]"


NO_INTERVAL = "(one run; no interval)"
"""What replaces an interval that the bootstrap drew from a single value per resample."""


def single_value(e: Entry | None, sc: PanelScores) -> bool:
    """Whether the interval of the score entry ``e`` (of one run's scores ``sc``) resamples a
    single value: one run per instance, and the instances fixed or only one of them defined
    (its bounds then equal its mean and say nothing)."""
    first = next(iter(sc.methods.values()), None)
    per_run = (first.per_run if first is not None else ()) or ((),)
    if e is None or e.mean is None or len(per_run[0]) != 1:
        return False
    defined = sum(v is not None for v in e.per_instance)
    return sc.ci.instances_fixed or defined <= 1


def score_text(e: Entry | None, sc: PanelScores) -> str:
    """``mean [lo, hi]`` of a score entry (a method's or a paired difference, with its
    ``per_instance``) of the scores ``sc`` (``mean (one run; no interval)`` where the interval
    resamples one value: :func:`single_value`), followed by how many instances the mean leaves
    out and why: ``0.700 [0.600, 0.800] (1 of 2 instances undefined: nothing beat random)``."""
    text = f"{e.mean:.3f} {NO_INTERVAL}" if single_value(e, sc) else _ci(e)
    per = e.per_instance if e is not None else ()
    missing = [i for i, v in enumerate(per) if v is None]
    if not missing:
        return text
    r_best, r_random = sc.r_best, sc.r_random

    def beaten(i: int) -> bool:  # some policy beat random there: the score is defined
        if i >= len(r_best) or i >= len(r_random):
            return True
        return None not in (r_best[i], r_random[i]) and r_best[i] > r_random[i]

    unbeaten = sum(not beaten(i) for i in missing)
    why = [(unbeaten, "nothing beat random"), (len(missing) - unbeaten, "no finite return")]
    why = [(k, what) for k, what in why if k]
    reasons = why[0][1] if len(why) == 1 else ", ".join(f"{k} {what}" for k, what in why)
    return f"{text} ({len(missing)} of {len(per)} instances undefined: {reasons})"


def _mean_std(values: Any) -> tuple[float, float]:
    arr = np.asarray(values, dtype=float)
    return float(arr.mean()), float(arr.std())


def _fmt(x: float) -> str:
    if not np.isfinite(x):
        return "nan"
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-2):
        return f"{x:.3e}"
    return f"{x:.1f}"


SCORE_NOTE = (
    "Score = (R - R_random) / (R_best - R_random) per instance, R_best the best mean return of "
    "any policy evaluated on it in this run (the oracle, every training expert, pi held at each "
    "training latent, the methods): at most 1 for every policy's mean, undefined where nothing "
    "beats random. Means with a 95% bootstrap interval over {over}. The oracle-ratio score, "
    "(R - R_random) / (R_oracle - R_random), is beside it for continuity with earlier figures."
)


def _score_lines(sc: PanelScores, names: list[str]) -> list[str]:
    """Paired differences, the oracle's check, and the instances without a score."""
    lines = ["", "| comparison (paired per instance) | mean difference [95% CI] | won / lost |",
             "|---|---|---|"]
    for name, d in sc.paired.items():
        lines.append(f"| {name} | {score_text(d, sc)} | {d.wins} / {d.losses} |")
    chk = sc.oracle_check
    lines += [
        "",
        f"Oracle within 5% of R_best on {chk.within_5pct} of {chk.defined} instances. "
        "R_best came from: "
        + ", ".join(f"{n}: {b}" for n, b in zip(names, sc.best_policy, strict=True))
        + ".",
    ]
    if sc.undefined:
        lines.append(f"No score (nothing beats random): {', '.join(sc.undefined)}.")
    return lines


def _ratio_text(sc: PanelScores, m: str) -> str:
    """Method ``m``'s oracle-ratio score, or ``-``."""
    ratio = sc.oracle_ratio.get(m)
    return "-" if ratio is None or ratio.mean is None else f"{ratio.mean:.3f}"


def provenance_text(git: dict[str, Any] | None) -> str:
    """The code a run came from: results.json's ``git`` (``experiments.document.git_state``)."""
    if not git or git.get("revision") is None:
        return "Code: not a git checkout (no revision recorded)."
    dirty = {True: ", with uncommitted changes to tracked files", False: ", no uncommitted changes",
             None: ""}[git.get("dirty")]  # fmt: skip
    return f"Code: git revision {git['revision']}{dirty}."


def copies(doc: dict[str, Any]) -> dict[str, int]:
    """Each scored method's number of instances on which every run returned the same: on a
    deterministic family a greedy method replays one episode, so those runs are copies."""
    sc = scores_of(doc)
    out = {m: sum(len(set(r)) == 1 for r in doc["methods"][m]["returns"])
           for m in _rows(doc, sc) if m in sc.methods}  # fmt: skip
    return {m: n for m, n in out.items() if n}


def copies_text(doc: dict[str, Any]) -> str:
    """``; every run the same return for PCA on 2 of 2 instances, ...`` where runs are copies."""
    runs, n = len(doc["methods"]["DPT"]["returns"][0]), len(doc["test_instances"])
    found = copies(doc) if runs > 1 else {}
    if not found:
        return ""
    per = ", ".join(f"{m} on {k} of {n}" for m, k in found.items())
    return (f"; all {runs} runs the same return (copies: one episode replayed) for {per} "
            "instances")


def write_table(
    path: Path, doc: dict[str, Any], paper: dict[str, Any], headlines: dict[str, Any] | None = None
) -> None:
    """Table 1's layout on the default instances (time and return per method, mean ± std over
    runs), the scores with intervals and paired differences, the panel, experts and the gap;
    with ``headlines`` (:func:`experiments.headlines.load`, for a single-seed run) each figure
    against where one new seed's should land (:func:`experiments.headlines.seed_lines`)."""
    names = [t["name"] for t in doc["test_instances"]]
    sc = scores_of(doc)
    lines = [
        f"# {doc['domain']}: first episode on a new instance"
        + (" (--quick budgets)" if doc.get("quick") else ""),
        "",
        f"Seed {doc['seed']}, {len(doc['methods']['DPT']['returns'][0])} run(s) per instance"
        f"{copies_text(doc)}. "
        "Returns are raw environment returns (sum of the per-step rewards of the first episode). "
        "Computation time is wall-clock seconds of the test phase per episode after compilation "
        "(compile time listed apart); for the oracle it is its DDQN training time on the instance.",
        "",
        *([provenance_text(doc["git"]), ""] if "git" in doc else []),
        SCORE_NOTE.format(over=sc.ci.over),
        "",
    ]
    if paper.get("unit_note"):
        lines += [paper["unit_note"], ""]
    ours = {"times": "time s (paper)", "returns": "return (paper)"}
    theirs = paper_columns(doc["domain"], paper)
    head = ["method", "compile s", "time s (ours)"]
    head += [ours["times"]] if "times" in theirs else []
    head += [f"return: {n} (ours)" for n in names]
    head += [ours["returns"]] if "returns" in theirs else []
    head += ["score [95% CI]", "oracle-ratio score"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in _rows(doc, sc):
        e = doc["methods"][m]
        t_mean, t_std = _mean_std(e["compute_s"])
        row = [m, f"{e['compile_s']:.1f}", f"{t_mean:.3g} ± {t_std:.2g}"]
        if "times" in theirs:
            row.append(theirs["times"].get(m, "-"))
        for i in range(len(names)):
            mu, sd = _mean_std(e["returns"][i])
            row.append(f"{_fmt(mu)} ± {_fmt(sd)}")
        if "returns" in theirs:
            row.append(theirs["returns"].get(m, "-"))
        row += [score_text(sc.methods.get(m), sc), _ratio_text(sc, m)]
        lines.append("| " + " | ".join(row) + " |")
    lines += _score_lines(sc, names)
    if "times" in theirs:
        lines += [
            "",
            "The paper's times come from its own hardware and budgets; ours from this run.",
        ]
    if doc.get("panel"):
        lines += ["", *_panel_lines(doc["panel"])]
    lines += [
        "",
        "## Experts (batch phase)",
        "",
        "Each expert's greedy return and the best constant-action policy's (the pre-flight "
        "check's), and the distilled "
        "pi(s, w) on the same instance, held at that instance's own latent and at the mean "
        "latent, acting as DPT acts (how well distillation kept each expert; - where an "
        "episode faulted).",
        "",
        "| training instance | greedy return | best constant-action return "
        "| pi at own latent | pi at mean latent |",
        "|---|---|---|---|---|",
    ]
    opt = lambda x: "-" if x is None else _fmt(x)  # noqa: E731
    pf = doc.get("preflight")
    constants = {row["name"]: row for row in (pf or {}).get("instances", [])}
    for e in doc["experts"]:
        c = constants.get(e["name"], {})
        const = (
            "- (every action faulted)"
            if c.get("best_constant_return") is None
            else f"{_fmt(c['best_constant_return'])} (action {c['best_constant_action']})"
        )
        if c.get("constant_faulted_actions"):
            const += f"; faulted: {c['constant_faulted_actions']}"
        # up to results format 2, an expert's greedy return is in ``experts``
        lines.append(
            f"| {e['name']} | {opt(c.get('greedy_return', e.get('greedy_return')))} | {const} "
            f"| {opt(e.get('distilled_return'))} | {opt(e.get('distilled_at_mean_return'))} |"
        )
    if pf:
        lines += ["", (
            f"Pre-flight check after the experts ({pf['episodes']} episodes each): "
            f"{pf['learned']} of {len(pf['instances'])} experts beat both random actions and the "
            "best constant action on their own instance"
            + (" by more than the standard error of each difference." if "rule" in pf else ".")
        )]
    if "transfer_gap" in doc:
        lines += ["", *_gap_lines(doc, sc, names)]
    if headlines is not None:
        from experiments.headlines import seed_lines

        lines += ["", *seed_lines(doc, headlines)]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


def _panel_lines(panel: dict[str, Any]) -> list[str]:
    """The panel: each method's score with its interval, the comparisons, the diagnostics."""
    names = [t["name"] for t in panel["test_instances"]]
    sc = scores_of(panel)
    lines = [
        f"## Panel: {len(names)} instances from the prior (test seed {panel.get('test_seed')}, "
        f"{panel.get('role', 'reported')}: no setting is chosen on it)",
        "",
        f"{len(panel['methods']['DPT']['returns'][0])} run(s) per instance; every episode of a "
        "method in one vmapped call. Intervals over " + sc.ci.over + ".",
        "",
        "| method | score [95% CI] | oracle-ratio score | per-instance scores |",
        "|---|---|---|---|",
    ]
    for m, e in sc.methods.items():
        per = " ".join("-" if v is None else f"{v:.2f}" for v in e.per_instance)
        lines.append(f"| {m} | {score_text(e, sc)} | {_ratio_text(sc, m)} | {per} |")
    lines += _score_lines(sc, names)
    s = panel["transfer_gap"]["summary"]
    fmt = lambda x: "-" if x is None else f"{x:.3f}"  # noqa: E731
    lines += [
        "",
        f"Diagnostics: pi at the mean latent {fmt(s['held_at_mean'])}, pi at the best training "
        f"latent (in hindsight) {fmt(s['held_at_best_latent'])}, best training expert "
        f"{fmt(s['best_expert'])}.",
    ]
    return lines


def _best_cell(scores: list, names: list[str]) -> str:
    """``score (name)`` of the best non-null entry of ``scores``, or ``-``."""
    finite = [(v, n) for v, n in zip(scores, names, strict=True) if v is not None]
    if not finite:
        return "-"
    v, n = max(finite)
    return f"{v:.2f} ({n})"


def _gap_lines(doc: dict[str, Any], sc: PanelScores, names: list[str]) -> list[str]:
    """Where the gap is: DPT against pi held at fixed latents and the training experts (``sc``:
    the scores of ``doc``)."""
    gap = doc["transfer_gap"]
    dpt = sc.methods["DPT"].per_instance
    cell = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    lines = [
        "## Where the gap is (scores against R_best, default instances)",
        "",
        "pi(s, w) held for the whole episode at the mean training latent (where DPT's w_b starts) "
        "and at the best single training latent, and the best training expert acting greedily "
        "(`transfer_gap` in results.json). pi good at some latent but DPT not: the inference "
        "missed it; pi poor at every latent: the needed behaviour is not in pi(s, w) there.",
        "",
        "| test instance | DPT | pi at mean latent | pi at best latent | best training expert |",
        "|---|---|---|---|---|",
    ]
    for i, name in enumerate(names):
        held = gap["held_scores"][i]
        lines.append(
            f"| {name} | {cell(dpt[i])} | {cell(held[-1])} | "
            f"{_best_cell(held[:-1], gap['held_latents'][:-1])} | "
            f"{_best_cell(gap['expert_scores'][i], gap['experts'])} |"
        )
    s = gap["summary"]
    lines.append(
        f"| mean | {cell(s['DPT'])} | {cell(s['held_at_mean'])} | "
        f"{cell(s['held_at_best_latent'])} | {cell(s['best_expert'])} |"
    )
    faulted = sum(map(sum, gap["held_faults"])) + sum(map(sum, gap["expert_faults"]))
    if faulted:
        lines.append(f"\n{faulted} reference (instance, policy) pair(s) faulted: no score.")
    return lines


def summary(doc: dict[str, Any]) -> str:
    """A plain-text table for the console (and the panel's scores, if any)."""
    names = [t["name"] for t in doc["test_instances"]]
    widths = [max(16, len(n)) for n in names]  # names in full: gymnax's share a long prefix
    heads = " ".join(f"{n:>{w}}" for n, w in zip(names, widths, strict=True))
    sc = scores_of(doc)
    methods = _rows(doc, sc)
    col = max(8, *map(len, methods))  # a method's name in full: a user's may be long
    rows = [f"{'method':<{col}} {'time s':>9} {heads}  score [95% CI]"]
    for m in methods:
        e = doc["methods"][m]
        t = np.mean(e["compute_s"])
        rets = " ".join(
            f"{_fmt(np.mean(e['returns'][i])):>{w}}" for i, w in enumerate(widths)
        )
        score = score_text(sc.methods.get(m), sc)
        rows.append(f"{m:<{col}} {t:>9.3g} {rets}  {score}".rstrip())
    for name, d in sc.paired.items():
        rows.append(f"{name}: {score_text(d, sc)}")
    if copies_text(doc):
        rows.append(f"{len(doc['methods']['DPT']['returns'][0])} runs per instance"
                    + copies_text(doc))  # fmt: skip
    panel = doc.get("panel")
    if panel:
        psc = scores_of(panel)
        rows.append(f"panel of {len(panel['test_instances'])}: " + ", ".join(
            f"{m} {score_text(e, psc)}" for m, e in psc.methods.items()
        ))
        rows += [f"panel {name}: {score_text(d, psc)}" for name, d in psc.paired.items()]
    return "\n".join(rows)
