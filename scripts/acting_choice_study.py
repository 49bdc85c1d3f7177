"""Issue 29's analyses of a finished HIV scaling study on the validation panel.

    python scripts/acting_choice_study.py variants --study runs/s29/val --artifacts \
        runs/s29/artifacts --num-train 10,40 --n 40 --powers 0,0.05
    python scripts/acting_choice_study.py diagnose --study runs/s29/val --artifacts \
        runs/s29/artifacts --num-train 10,40 --n 40
    python scripts/acting_choice_study.py merge --study runs/s29/val --variant runs/s29/val_ia \
        --n 10

- ``variants``: DPT-BPR at other likelihood powers (``eval.bpr_power``) on the study's points, with
  the study's keys, scored on the study's yardstick, paired against the study's DPT.
- ``diagnose``: where the return-aware choice falls short. The batch's candidates on each panel
  patient, chosen in hindsight, by a one-hot posterior on the best training patient, by the
  training patient nearest in the true parameters, by DPT-BPR, and with no data at all.
- ``merge``: a variant study (e.g. ``--inference-aware``) against the default on one yardstick,
  ``R_best`` the larger of the two studies'.

The study must have been run with ``--with-bpr --oracle-num-train`` equal to the smallest N and
seeds 0, 1, 2 (docs/results.md#choosing-how-to-act-on-a-new-instance-issue-29). Validation panels
only: the reported panels are never used to choose.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dpt_jax.transfer import reuse, scores  # noqa: E402
from dpt_jax.transfer.evaluate import test_phase  # noqa: E402
from dpt_jax.transfer.keys import run_keys  # noqa: E402
from dpt_jax.transfer.progress import null_progress  # noqa: E402
from experiments.scaling.evaluation import load_batch, shared_oracle  # noqa: E402
from experiments.scaling.study import parse_args  # noqa: E402

SEEDS = (0, 1, 2)


def _study(args: argparse.Namespace):
    sizes = [int(n) for n in args.num_train.split(",")]
    return parse_args([
        "--domain", "hiv", "--num-train", args.num_train, "--seeds", "0,1,2",
        "--test-seed", "777", "--oracle-num-train", str(min(sizes)), "--with-bpr",
        "--out", str(args.study), "--artifacts", str(args.artifacts), "--no-progress",
    ])


def _yardstick(study_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    doc = json.loads((study_dir / "scaling.json").read_text())
    return np.array(doc["r_best"], float), np.array(doc["r_random"], float)


def _point(study_dir: Path, n: int, seed: int) -> dict:
    return json.loads((study_dir / "points" / f"N{n}_seed{seed}.json").read_text())


def _entry(a: np.ndarray) -> str:
    m = scores.bootstrap_mean(a)
    return f"{m['mean']:.3f} [{m['lo']:.3f}, {m['hi']:.3f}]"


def _paired(a: np.ndarray, b: np.ndarray) -> str:
    d = scores.paired_difference(a, b)
    return f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] ({d['wins']} / {d['losses']})"


def variants(args: argparse.Namespace) -> None:
    study = _study(args)
    r_best, r_rand = _yardstick(args.study)
    oracle, _ = shared_oracle(study, null_progress, print)
    for power in (float(p) for p in args.powers.split(",")):
        mine, dpt = [], []
        for seed in SEEDS:
            domain, config, keys, art = load_batch(study, args.n, seed)
            config = config.replace(**{"eval.bpr_power": power})
            ek = run_keys(keys.panel.test, domain.num_test, config.eval.num_runs)
            out = test_phase(domain, art, config, oracle, ek, timed=False, include=("DPT-BPR",))
            mine.append(scores.normalize(out["DPT-BPR"].returns, r_rand, r_best))
            theirs = np.asarray(_point(args.study, args.n, seed)["methods"]["DPT"]["returns"])
            dpt.append(scores.normalize(theirs.astype(float), r_rand, r_best))
        a, b = np.stack(mine), np.stack(dpt)
        per_seed = " / ".join(f"{np.nanmean(x):.3f}" for x in a)
        print(f"N={args.n} DPT-BPR power {power}: {_entry(a)}; - DPT {_paired(a, b)}; "
              f"per seed {per_seed}")


def diagnose(args: argparse.Namespace) -> None:
    study = _study(args)
    r_best, r_rand = _yardstick(args.study)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in (
        "hindsight", "one-hot posterior on the best training patient", "nearest true parameters",
        "DPT-BPR", "no data (best on average)", "DPT")}
    for seed in SEEDS:
        domain, _, _, art = load_batch(study, args.n, seed)
        p = _point(args.study, args.n, seed)
        cand = np.concatenate(
            [np.mean(p["held_returns"], -1), np.mean(p["expert_returns"], -1)], axis=1
        )  # the reuse stage's column order: pi held at each latent and the mean, then experts
        on_test = scores.normalize(cand, r_rand, r_best)
        table = np.asarray(reuse.candidate_scores(art.reuse))
        pick = table.argmax(axis=1)  # each training patient's best candidate
        leaves = lambda t: np.log(np.stack(  # noqa: E731
            [np.asarray(x) for x in jax.tree_util.tree_leaves(t)], axis=1))
        train, test = leaves(domain.train_params), leaves(domain.test_params)
        near = np.argmin((((test[:, None] - train[None]) / (train.std(0) + 1e-9)) ** 2).sum(-1), 1)
        rows["hindsight"].append(np.nanmax(on_test, axis=1))
        rows["one-hot posterior on the best training patient"].append(
            np.nanmax(on_test[:, pick], axis=1))
        rows["nearest true parameters"].append(on_test[np.arange(len(near)), pick[near]])
        rows["no data (best on average)"].append(on_test[:, table.mean(axis=0).argmax()])
        for m in ("DPT-BPR", "DPT"):
            ret = np.mean(np.asarray(p["methods"][m]["returns"], float), axis=-1)
            rows[m].append(scores.normalize(ret, r_rand, r_best))
    for name, v in rows.items():
        print(f"N={args.n} {name}: {_entry(np.stack(v)[..., None])}")


def merge(args: argparse.Namespace) -> None:
    (rb_a, rr), (rb_b, rr_b) = _yardstick(args.study), _yardstick(args.variant)
    if not np.allclose(rr, rr_b):
        raise SystemExit("the studies ran other panels or keys: their random returns differ")
    r_best = np.fmax(rb_a, rb_b)

    def per(study_dir: Path, method: str) -> np.ndarray:
        out = []
        for seed in SEEDS:
            p = _point(study_dir, args.n, seed)
            if method == "pi at the best latent":
                r = np.nanmax(np.mean(p["held_returns"], -1)[:, :-1], axis=1)[:, None]
            else:
                r = np.asarray(p["methods"][method]["returns"], float)
            out.append(scores.normalize(r, rr, r_best))
        return np.stack(out)

    for method in ("DPT", "DPT-BPR", "pi at the best latent"):
        print(f"N={args.n} {method}: default {_entry(per(args.study, method))}, variant "
              f"{_entry(per(args.variant, method))}")
    for method in ("DPT", "DPT-BPR"):
        print(f"N={args.n} variant - default, {method}: "
              f"{_paired(per(args.variant, method), per(args.study, method))}")
    gap = per(args.variant, "pi at the best latent")
    dpt = np.nanmean(per(args.variant, "DPT"), axis=-1, keepdims=True)
    print(f"N={args.n} variant's inference gap (pi at the best latent - DPT): {_paired(gap, dpt)}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("variants", "diagnose", "merge"):
        q = sub.add_parser(name)
        q.add_argument("--study", type=Path, required=True, help="the scaling study's --out")
        q.add_argument("--n", type=int, required=True, help="the batch size to analyse")
        if name != "merge":
            q.add_argument("--artifacts", type=Path, required=True)
            q.add_argument("--num-train", required=True, help="the study's --num-train")
        if name == "variants":
            q.add_argument("--powers", default="0,0.05", help="eval.bpr_power values")
        if name == "merge":
            q.add_argument("--variant", type=Path, required=True, help="the variant study's --out")
    args = p.parse_args(argv)
    {"variants": variants, "diagnose": diagnose, "merge": merge}[args.what](args)


if __name__ == "__main__":
    main()
