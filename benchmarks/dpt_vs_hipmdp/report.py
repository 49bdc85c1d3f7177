"""The benchmark's report: the paper's figures beside ours, the issue's targets, the table."""

from __future__ import annotations

from typing import Any

from benchmarks.dpt_vs_hipmdp.artifacts import HIPMDP_ORIGINAL_EPISODES

PAPER = {"DPT": "1.1e3-1.2e3", "HiP-MDP": "1.0e4-1.9e4", "PCA": "17-181"}
"""Table 1 of the DPT paper: computation seconds of one first episode (range over its domains)."""
PAPER_NOTE = (
    "Paper: Table 1 of Yao et al. 2018, seconds per first episode, the range over its domains, on "
    "the authors' hardware (different from this machine; not a like-for-like comparison)."
)
TARGETS = {
    "hipmdp_over_dpt_min": 8.0,
    "hiv_dpt_first_episode_max_s": 2.0,
    "hiv_dpt_100_instances_max_s": 10.0,
    "compile_max_s": 30.0,
}
"""The issue's targets (2-core CPU, after compilation)."""


def _s(seconds: float | None) -> str:
    """Seconds, or ``-`` in a document from before the method was timed."""
    return "-" if seconds is None else f"{seconds:.3g}"


def check_targets(doc: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets against the measured numbers (None where not measured)."""
    t, out = TARGETS, {}
    for d, r in doc["domains"].items():
        out[f"{d}.HiP-MDP_over_DPT>={t['hipmdp_over_dpt_min']:g}"] = bool(
            r["HiP-MDP_over_DPT"] >= t["hipmdp_over_dpt_min"]
        )
        out[f"{d}.max_compile_s<={t['compile_max_s']:g}"] = bool(
            max(r["compile_s"].values()) <= t["compile_max_s"]
        )
    if "hiv" in doc["domains"]:
        r = doc["domains"]["hiv"]
        out[f"hiv.DPT_s<={t['hiv_dpt_first_episode_max_s']:g}"] = bool(
            r["DPT_s"] <= t["hiv_dpt_first_episode_max_s"]
        )
        hundred = r["scaling"]["DPT"].get("100")
        cap = t["hiv_dpt_100_instances_max_s"]
        out[f"hiv.DPT_100_instances_s<={cap:g}"] = (
            None if hundred is None else bool(hundred["total_s"] <= cap)
        )
    return out


def _sum_text(entry: dict[str, Any], prefix: str, rest_is: str) -> str:
    """``SUM (P% of the whole), rest R (what)``; no rest where the pieces exceed the whole."""
    total, share = entry[f"{prefix}parts_sum_s"], entry[f"{prefix}parts_over_total"]
    text = f"{total:.3g}" + ("" if share is None else f" ({100 * share:.0f}% of the whole)")
    rest = entry.get(f"{prefix}rest_s")
    if rest is None:
        return text + ", more than the whole: no rest derived"
    return text + f", rest {rest:.3g} ({rest_is})"


def _breakdown(d: str, b: dict[str, Any]) -> list[str]:
    dp, hp = b["DPT"], b["HiP-MDP"]
    return [
        f"- {d}: DPT {dp['total_s']:.3g}; pieces timed alone: latent inference "
        f"{dp['latent_inference_s']:.3g} ({dp['num_updates']} x refit_latent) + acting "
        f"{dp['acting_s']:.3g} + environment {dp['environment_s']:.3g} = "
        + _sum_text(dp, "", "scan and buffer"),
        f"  HiP-MDP {hp['total_s']:.3g}; pieces timed alone: {hp['num_plans']} plans x "
        f"{hp['plan_s_per_plan']:.3g} = {hp['planning_s']:.3g} + latent inference "
        f"{hp['latent_inference_s']:.3g} = " + _sum_text(hp, "", "acting, environment, buffer"),
        f"  one plan {hp['plan_s_per_plan']:.3g}; pieces timed alone: BNN rollouts "
        f"{hp['bnn_rollouts_s_per_plan']:.3g} + {hp['ddqn_updates_per_plan']} DDQN updates "
        f"{hp['ddqn_updates_s_per_plan']:.3g} = "
        + _sum_text(hp, "plan_", "buffer writes, masking"),
    ]


def _scaling(domains: dict[str, Any]) -> list[str]:
    sizes = sorted({int(n) for r in domains.values() for n in r["scaling"]["DPT"]})
    lines = ["| domain | method | " + " | ".join(f"n={n}" for n in sizes) + " |",
             "|---|---|" + "---|" * len(sizes)]
    for d, r in domains.items():
        for m, per in r["scaling"].items():
            cells = [
                f"{per[str(n)]['total_s']:.3g} ({per[str(n)]['per_instance_s']:.2g})"
                if str(n) in per else "-"
                for n in sizes
            ]
            lines.append(f"| {d} | {m} | " + " | ".join(cells) + " |")
    return lines


def format_table(doc: dict[str, Any]) -> str:
    """The printed report: Table 1 beside ours, the breakdown, scaling and compile times."""
    domains = doc["domains"]
    lines = [
        "First episode on a new instance, seconds after compilation (median of "
        f"{doc['repeats']}, HiP-MDP {doc['hipmdp_repeats']}); {doc['machine']['cpu_count']} "
        f"CPU(s), backend {doc['machine']['jax_backend']}"
        + (", QUICK budgets" if doc["quick"] else ""),
        "",
        "| domain | DPT | HiP-MDP | PCA | robust | HiP-MDP/DPT | HiP-MDP sim. episodes "
        "| paper DPT | paper HiP-MDP | paper PCA |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for d, r in domains.items():
        lines.append(
            f"| {d} | {r['DPT_s']:.3g} | {r['HiP-MDP_s']:.3g} | {r['PCA_s']:.3g} | "
            f"{_s(r.get('robust_s'))} | "
            f"{r['HiP-MDP_over_DPT']:.1f}x | {r['schedule']['hipmdp_simulated_episodes']} | "
            f"{PAPER['DPT']} | {PAPER['HiP-MDP']} | {PAPER['PCA']} |"
        )
    lines += ["", PAPER_NOTE, "", "Where the time goes (seconds per first episode):", ""]
    for d, r in domains.items():
        lines += _breakdown(d, r["breakdown"])
    lines += ["", "Adapting to n new instances at once (vmapped): total s (per instance s)", ""]
    lines += _scaling(domains)
    lines += ["", "Compile seconds (largest first):", ""]
    for d, r in domains.items():
        top = sorted(r["compile_s"].items(), key=lambda kv: -kv[1])
        lines.append(f"- {d}: " + ", ".join(f"{k} {v:.1f}" for k, v in top[:4]))
    lines += ["", "Targets: " + ", ".join(f"{k}: {v}" for k, v in doc["targets"].items())]
    for d, r in domains.items():
        if r["artifacts"].get("note"):
            lines.append(f"Note ({d}): {r['artifacts']['note']}")
        if r["artifacts"]["trained_stages"]:
            lines.append(
                f"Note ({d}): trained {r['artifacts']['trained_stages']} with "
                f"{r['artifacts']['budget']} budgets for this run"
            )
    if doc["quick"]:
        lines.append(
            "Note: --quick lowers the HiP-MDP simulated episodes per plan (original: "
            f"{HIPMDP_ORIGINAL_EPISODES}) and every other budget; the ratio is not the default one."
        )
    return "\n".join(lines)
