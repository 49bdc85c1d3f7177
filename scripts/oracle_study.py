"""How strong is the oracle? Its variants against R_best on a validation panel (HIV by default).

    python scripts/oracle_study.py --from runs/hiv --num-test 20 --test-seed 777 \
        --variants fresh,snapshot,warm,warm2 --out runs/oracle_study

Reuses the batch phase checkpointed in ``--from`` (run ``python -m experiments.hiv`` first), runs
the test phase once (all methods, the transfer gap's references), then trains each oracle variant
on the panel and reports, per variant, on how many patients it is within 5% of R_best (score
>= 0.95, R_best over every policy including that variant) and what it cost. Validation seeds
only: the reported panels are never used here. Results: ``OUT/oracle_study.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from dpt_jax.artifacts import StageCache, atomic_write_bytes, atomic_write_json
from dpt_jax.transfer import diagnostics
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.evaluate import EvalResults, MethodResults, score, test_phase
from dpt_jax.transfer.keys import run_keys, stage_keys
from dpt_jax.transfer.oracle import train_oracle

VARIANTS = {
    "fresh": {"oracle.starts": ("fresh",), "oracle.snapshot_episodes": 0},
    "snapshot": {"oracle.starts": ("fresh",), "oracle.snapshot_episodes": 1},
    "warm": {"oracle.starts": ("expert",), "oracle.snapshot_episodes": 1},
    "mixed": {"oracle.starts": ("fresh", "expert"), "oracle.snapshot_episodes": 1},
    "snapshot3": {"oracle.starts": ("fresh",) * 3, "oracle.snapshot_episodes": 1},
    "warm400": {
        "oracle.starts": ("expert",), "oracle.snapshot_episodes": 1, "oracle.episodes": 400
    },
}
"""Oracle settings tried (OracleConfig fields); HIV's greedy episodes are deterministic, so one
scoring episode is exact there."""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", default="hiv", choices=["hiv", "acrobot"])
    p.add_argument("--from", dest="src", type=Path, default=Path("runs/hiv"))
    p.add_argument("--num-test", type=int, default=20)
    p.add_argument("--test-seed", type=int, default=777)
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variants", default="fresh,snapshot,warm")
    p.add_argument("--out", type=Path, default=Path("runs/oracle_study"))
    args = p.parse_args(argv)
    names = args.variants.split(",")
    bad = [v for v in names if v not in VARIANTS]
    if bad:
        print(f"error: unknown variant(s) {bad}; choose from {sorted(VARIANTS)}", file=sys.stderr)
        return 2
    if args.domain == "hiv":
        from experiments.hiv import SPEC
    else:
        from experiments.acrobot import SPEC
    config = SPEC.config.replace(**{"eval.num_runs": args.runs})
    domain = SPEC.build_domain(args.num_test, None, test_seed=args.test_seed)
    cache = StageCache(args.src / "artifacts", on_event=print)
    stage = stage_keys(args.seed)
    oracle_key = stage.default.oracle
    art = train_batch(domain, config.batch, stage.batch, cache)
    keys = run_keys(stage.default.test, domain.num_test, args.runs)
    base = {"name": "none"}
    t0 = time.perf_counter()
    # the methods and the references, once (the oracle row is replaced per variant below); kept
    # in OUT/test_phase.json so that later variants on the same panel reuse them
    saved = args.out / "test_phase.json"
    setting = [args.domain, args.num_test, args.test_seed, args.runs, args.seed, str(args.src)]
    if saved.exists() and json.loads(saved.read_text())["setting"] == setting:
        doc = json.loads(saved.read_text())
        results = {m: MethodResults(**{k: np.asarray(v) if isinstance(v, list) else v
                                       for k, v in r.items()}) for m, r in doc["results"].items()}
        gap = diagnostics.TransferGap(**{k: np.asarray(v) for k, v in doc["gap"].items()})
    else:
        first = train_oracle(domain, config.replace(**{"oracle.episodes": 1,
                                                       "oracle.starts": ("fresh",)}), oracle_key)
        results = test_phase(domain, art, config, first, keys, timed=False,
                             include=("DPT", "HiP-MDP", "PCA", "random"))
        gap = diagnostics.TransferGap(*(np.asarray(x) for x in diagnostics.transfer_gap(
            domain, art, config.eval.epsilon, config.batch.ddqn, keys)))
        atomic_write_json(saved, {
            "setting": setting,
            "results": {m: {"returns": r.returns, "compute_s": r.compute_s, "rewards": r.rewards,
                            "faults": r.faults, "compile_s": r.compile_s, "paths": r.paths}
                        for m, r in results.items()},
            "gap": {k: np.asarray(v).tolist() for k, v in gap._asdict().items()},
        })
    base["test_phase_s"] = time.perf_counter() - t0
    rows = []
    for name in names:
        cfg = config.replace(**VARIANTS[name])
        t = time.perf_counter()
        oracle = train_oracle(domain, cfg, oracle_key, art.experts.q_params)
        train_s = time.perf_counter() - t
        results["oracle"] = test_phase(domain, art, cfg, oracle, keys, include=("oracle",))[
            "oracle"]
        sc = score(domain, EvalResults(methods=results, gap=gap, oracle=oracle, keys=None))
        ratio = np.asarray(
            [np.nan if v is None else v for v in sc["methods"]["oracle"]["per_instance"]]
        )
        rows.append({
            "variant": name,
            "settings": VARIANTS[name],
            "within_5pct": sc["oracle_check"]["within_5pct"],
            "defined": sc["oracle_check"]["defined"],
            "oracle_score": sc["methods"]["oracle"],
            "oracle_scores": ratio.tolist(),
            "DPT": sc["methods"]["DPT"]["mean"],
            "best_policy": sc["best_policy"],
            "train_s": train_s,
            "warm_start_expert": np.asarray(oracle.warm_start_expert).tolist(),
        })
        print(
            f"{name}: within 5% of R_best on {rows[-1]['within_5pct']}/{rows[-1]['defined']}, "
            f"oracle score {sc['methods']['oracle']['mean']:.3f}, train {train_s:.0f} s",
            flush=True,
        )
        doc = {"domain": args.domain, "num_test": args.num_test, "test_seed": args.test_seed,
               "seed": args.seed, "runs": args.runs, **base, "variants": rows}
        atomic_write_json(args.out / "oracle_study.json", doc)
    lines = [
        f"# Oracle study: {args.domain}, {args.num_test} validation instances "
        f"(--test-seed {args.test_seed}), seed {args.seed}",
        "",
        "| variant | settings | within 5% of R_best | oracle score [95% CI] | train s |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        s = r["oracle_score"]
        lines.append(
            f"| {r['variant']} | {json.dumps(r['settings'])} | {r['within_5pct']} / "
            f"{r['defined']} | {s['mean']:.3f} [{s['lo']:.3f}, {s['hi']:.3f}] | "
            f"{r['train_s']:.0f} |"
        )
    atomic_write_bytes(args.out / "oracle_study.md", ("\n".join(lines) + "\n").encode())
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
