"""DPT-BPR on a finished ``--seeds`` run, from its checkpoints: paired against the run's DPT.

    python scripts/bpr_on_runs.py runs/cartpole_seeds -- --env CartPole-v1 \
        --vary length=0.3,masspole=0.3

After ``--`` come the experiment's own flags: ``experiments.gymnax``'s by default, or
``--experiment NAME`` first for ``experiments.NAME``. For every finished ``DIR/seed_N`` it loads
the batch phase and the oracles (nothing retrains), runs only DPT-BPR (issue 29's return-aware
choice; docs/results.md#the-methods) with the run's own test keys on the default set and the
panel, scores it on the run's ``R_best`` (raised to its own mean where it does better) and
prints DPT, DPT-BPR, robust and DPT-BPR − DPT over seeds × instances (× runs), paired per
(seed, instance, run). A measurement of an option, not a choice: the recommended method stays
DPT.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dpt_jax.artifacts import StageCache  # noqa: E402
from dpt_jax.transfer import scores  # noqa: E402
from dpt_jax.transfer.batch import train_batch  # noqa: E402
from dpt_jax.transfer.evaluate import evaluate  # noqa: E402
from dpt_jax.transfer.keys import stage_keys  # noqa: E402
from experiments import runner  # noqa: E402


def _spec_and_args(flags: list[str]):
    name = "gymnax"
    if flags[:1] == ["--experiment"]:
        name, flags = flags[1], flags[2:]
    module = importlib.import_module(f"experiments.{name}")
    spec = module.spec_from_argv(flags) if name == "gymnax" else module.SPEC
    args, _ = runner.parse_args(spec, flags)
    return spec, args


def _set_scores(part: dict, bpr: np.ndarray) -> dict[str, np.ndarray]:
    """Scores (instances, runs) of DPT, robust and DPT-BPR on one seed's ``part`` of results."""
    r_random = np.array(part["scores"]["r_random"], float)
    r_best = np.maximum(np.array(part["scores"]["r_best"], float), bpr.mean(axis=1))
    out = {"DPT-BPR": scores.normalize(bpr, r_random, r_best)}
    for name in ("DPT", "robust"):
        out[name] = scores.normalize(np.array(part["methods"][name]["returns"], float),
                                     r_random, r_best)  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    cut = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(prog="python scripts/bpr_on_runs.py")
    p.add_argument("run_dir", type=Path)
    opts = p.parse_args(argv[:cut])
    spec, args = _spec_and_args(argv[cut + 1:])
    seeds = sorted(int(d.name.split("_")[1]) for d in opts.run_dir.glob("seed_*")
                   if (d / "results.json").exists())  # fmt: skip
    table: dict[str, dict[str, list[np.ndarray]]] = {"default": {}, "panel": {}}
    config = runner.config_for(spec, False, runner.num_train(spec, args))  # the same every seed
    domain = runner.build_domain(spec, args, None, None)
    panel = runner.panel_domain(spec, args)
    for seed in seeds:
        out = opts.run_dir / f"seed_{seed}"
        doc = json.loads((out / "results.json").read_text())
        keys = stage_keys(seed)
        cache = StageCache(out / "artifacts", mode="load")
        art = train_batch(domain, config.batch, keys.batch, cache)
        sets = [("default", domain, keys.default, config, doc)]
        if panel is not None:
            runs = min(spec.panel_runs, config.eval.num_runs)
            sets.append(("panel", panel, keys.panel, config.replace(**{"eval.num_runs": runs}),
                         doc["panel"]))  # fmt: skip
        for part, test_set, set_keys, cfg, part_doc in sets:
            res = evaluate(test_set, art, cfg, set_keys, batch_key=keys.batch, cache=cache,
                           timed=False, include=("DPT-BPR",))  # fmt: skip
            bpr = np.asarray(res.methods["DPT-BPR"].returns, float)
            for name, s in _set_scores(part_doc, bpr).items():
                table[part].setdefault(name, []).append(s)
            print(f"seed {seed} {part}: DPT-BPR returns per instance "
                  f"{np.round(bpr.mean(axis=1), 1).tolist()}", flush=True)  # fmt: skip
    for part, by_method in table.items():
        if not by_method:
            continue
        stacked = {n: np.stack(v) for n, v in by_method.items()}  # (seeds, instances, runs)
        print(f"\n{part} ({stacked['DPT'].shape[1]} instances x {stacked['DPT'].shape[2]} runs,"
              f" seeds {seeds})")  # fmt: skip
        for name in ("DPT", "DPT-BPR", "robust"):
            m = scores.bootstrap_mean(stacked[name])
            per = " · ".join(f"{x:.3f}" for x in stacked[name].mean(axis=(1, 2)))
            print(f"  {name:8} {m['mean']:.3f} [{m['lo']:.3f}, {m['hi']:.3f}]  seeds {per}")
        for a, b in (("DPT-BPR", "DPT"), ("DPT-BPR", "robust")):
            d = scores.paired_difference(stacked[a], stacked[b])
            print(f"  {a} - {b}: {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] "
                  f"({d['wins']} / {d['losses']})")  # fmt: skip


if __name__ == "__main__":
    main()
