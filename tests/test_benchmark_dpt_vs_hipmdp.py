"""``python -m benchmarks.dpt_vs_hipmdp``: a tiny navigation run end to end (slow: it trains and
compiles about twenty functions), the schedule counts it reports and artifacts where the
experiment runner finds them; and, fast, its CLI, its probe of checkpoints, its buffer masks,
its accounting, round-robin timing and report from given numbers."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import jax
import numpy as np
import pytest

from benchmarks import timing
from benchmarks.dpt_vs_hipmdp import __main__ as bench
from benchmarks.dpt_vs_hipmdp import artifacts as bench_artifacts
from benchmarks.dpt_vs_hipmdp.measure import account
from benchmarks.dpt_vs_hipmdp.pieces import seen_masks
from dpt_jax.artifacts import StageCache
from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.config import BatchConfig, EvalConfig, TransferConfig
from dpt_jax.transfer.keys import stage_keys
from dpt_jax.transfer.stages import BATCH_STAGES, batch_identities
from experiments import navigation as nav_exp
from experiments.runner import config_for

TINY = TransferConfig(
    batch=BatchConfig(
        ddqn=DDQNConfig(hidden=(16,), num_episodes=2, buffer_capacity=500),
        bnn=BNNConfig(hidden=(8,), latent_dim=2, num_samples=2, num_alternations=1,
                      posterior_steps=5, latent_steps=5),
        policy=PolicyConfig(hidden=(8,), num_steps=10),
        expert_rollout_episodes=1,
        bnn_max_transitions=200,
    ),
    eval=EvalConfig(
        update_every=5, max_updates=3, epsilon=0.1, infer_steps=2, hipmdp_model_samples=2,
        hipmdp_ddqn=DDQNConfig(hidden=(16,), num_episodes=1, buffer_capacity=300),
    ),
)


def _assert_no_negative_printed(printed: str) -> None:
    """No number in the breakdown's lines is negative."""
    lines = printed.split("Where the time goes")[1].split("Adapting to n")[0]
    assert "pieces timed alone" in lines
    assert not re.search(r"(?<![\w.])-\d", lines), lines


@pytest.mark.slow
def test_quick_navigation_run(tmp_path, monkeypatch, capsys):
    spec = dataclasses.replace(nav_exp.SPEC, config=TINY)  # --quick caps it no further
    monkeypatch.setattr(nav_exp, "SPEC", spec)
    out, root = tmp_path / "bench.json", tmp_path / "runs"
    argv = ["--quick", "--domains", "navigation", "--repeats", "1", "--scaling", "1,2"]
    assert bench.main(argv + ["--out", str(out), "--artifacts-root", str(root)]) == 0
    doc = json.loads(out.read_text())
    assert doc["quick"] is True and list(doc["domains"]) == ["navigation"]
    assert doc["machine"]["cpu_count"] >= 1 and doc["versions"]["jax"] == jax.__version__
    d = doc["domains"]["navigation"]
    for m in ("DPT_s", "HiP-MDP_s", "PCA_s"):
        assert math.isfinite(d[m]) and d[m] > 0, m
    # HiP-MDP plans 4 times (100 simulated steps and 50 DDQN updates each) besides DPT's work.
    assert d["HiP-MDP_over_DPT"] > 1.0
    assert {"DPT", "HiP-MDP", "PCA", "HiP-MDP.plan", "DPT.latent_inference",
            "scaling.DPT.2", "scaling.PCA.1"} <= set(d["compile_s"])
    assert all(v > 0 for v in d["compile_s"].values())

    # Navigation: 100 steps, an update every 5 for at most 3 updates; one plan before acting.
    b = d["breakdown"]
    assert b["DPT"]["num_updates"] == 3 and b["HiP-MDP"]["num_plans"] == 4
    # 1 simulated episode x ceil(100 / train_every 10) blocks x 5 updates per block.
    assert b["HiP-MDP"]["ddqn_updates_per_plan"] == 50
    for k in ("latent_inference_s", "acting_s", "environment_s"):
        assert b["DPT"][k] > 0, k
    # HiP-MDP's latent inference is DPT's measurement; the wholes are the table's numbers.
    assert b["HiP-MDP"]["latent_inference_s"] == b["DPT"]["latent_inference_s"]
    assert b["DPT"]["total_s"] == d["DPT_s"] and b["HiP-MDP"]["total_s"] == d["HiP-MDP_s"]
    assert b["HiP-MDP"]["planning_s"] == pytest.approx(4 * b["HiP-MDP"]["plan_s_per_plan"])
    assert len(d["runs_s"]["DPT"]) == 1 and len(d["runs_s"]["HiP-MDP"]) == 1
    assert set(d["scaling"]["DPT"]) == set(d["scaling"]["PCA"]) == {"1", "2"}

    art = d["artifacts"]
    assert art["budget"] == "quick" and art["loaded_stages"] == []
    assert art["trained_stages"] == list(BATCH_STAGES) and art["train_s"] > 0
    assert d["schedule"]["hipmdp_simulated_episodes"] == 1
    printed = capsys.readouterr().out
    assert "| navigation |" in printed and "trained ['experts'" in printed
    _assert_no_negative_printed(printed)

    # The artifacts are where `python -m experiments.navigation --quick` (default --out under
    # ROOT, seed 0) looks for them: loading them trains nothing.
    cache = StageCache(root / "navigation-quick" / "artifacts", mode="load")
    train_batch(spec.build_domain(None, None), config_for(spec, True, None).batch,
                stage_keys(0).batch, cache)


@pytest.mark.parametrize("argv", [
    ["--domains", "mars"], ["--domains", ","], ["--repeats", "0"], ["--scaling", "1,x"],
    ["--scaling", "0"], ["--hipmdp-episodes", "0"], ["--hipmdp-repeats", "0"], ["--seed", "-1"],
])
def test_cli_errors(argv, capsys):
    assert bench.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


def test_flag_defaults_follow_quick():
    full, quick = bench.parse_args([]), bench.parse_args(["--quick", "--repeats", "5"])
    assert full.scaling == [1, 10, 100] and quick.scaling == [1, 10]
    assert full.hipmdp_repeats == 3 and quick.hipmdp_repeats == 5
    assert bench.parse_args(["--domains", "hiv,navigation,hiv"]).domains == ["hiv", "navigation"]


def test_probe_finds_the_pipelines_checkpoints(tmp_path):
    """Stages are probed under the pipeline's key derivation, in training order, without
    loading or training anything."""
    domain = nav_exp.SPEC.build_domain(None, None)
    cache = StageCache(tmp_path)
    ids = batch_identities(domain, TINY.batch, stage_keys(3).batch)
    assert bench_artifacts.missing_stage(domain, TINY, 3, tmp_path) == "experts"
    cache.store("experts", ids.experts, {"x": np.zeros(1)})
    assert bench_artifacts.missing_stage(domain, TINY, 3, tmp_path) == "bnn"
    assert bench_artifacts.missing_stage(domain, TINY, 0, tmp_path) == "experts"  # other seed
    for stage in ("bnn", "distill", "pca", "robust"):
        cache.store(stage, getattr(ids, stage), {"x": np.zeros(1)})
    assert bench_artifacts.missing_stage(domain, TINY, 3, tmp_path) is None
    other = TINY.replace(**{"batch.pca_components": 2})  # retrains the PCA stage only
    assert bench_artifacts.missing_stage(domain, other, 3, tmp_path) == "pca"


def test_unreadable_default_artifacts_are_an_error_not_a_training(tmp_path, monkeypatch, capsys):
    """Default-budget stages the probe finds are loaded, never retrained: a checkpoint that does
    not load exits 4 naming the stage (the quick budgets would retrain it)."""
    monkeypatch.setattr(nav_exp, "SPEC", dataclasses.replace(nav_exp.SPEC, config=TINY))
    domain = nav_exp.SPEC.build_domain(None, None)
    directory = bench_artifacts.artifact_dir(tmp_path, "navigation", False)
    ids = batch_identities(domain, TINY.batch, stage_keys(0).batch)
    for stage in BATCH_STAGES:
        StageCache(directory).store(stage, getattr(ids, stage), {"x": np.zeros(1)})
    argv = ["--domains", "navigation", "--artifacts-root", str(tmp_path)]
    assert bench.main(argv + ["--out", str(tmp_path / "b.json")]) == 4
    captured = capsys.readouterr()
    assert captured.err.startswith("artifact error: stage 'experts' has no valid checkpoint")
    assert "not used" in captured.out and not (tmp_path / "b.json").exists()


def test_artifact_dirs_are_the_experiments_default_out(tmp_path):
    assert bench_artifacts.artifact_dir(tmp_path, "hiv", False) == tmp_path / "hiv" / "artifacts"
    assert bench_artifacts.artifact_dir(tmp_path, "hiv", True) == (
        tmp_path / "hiv-quick" / "artifacts"
    )


def test_seen_masks_match_the_episode_buffer():
    valid = np.ones(12, bool)
    valid[7] = False  # a faulty transition is never used
    masks = np.asarray(seen_masks(jax.numpy.asarray(valid), 4, 3))
    want = np.zeros((3, 12), bool)
    for j in range(3):
        want[j, : 4 * (j + 1)] = True
    want[:, 7] = False
    np.testing.assert_array_equal(masks, want)


def test_account_never_reports_a_negative_rest():
    assert account(2.0, {"a": 0.5, "b": 1.0}) == {
        "parts_sum_s": 1.5,
        "parts_over_total": 0.75,
        "rest_s": 0.5,
    }
    # The HiP-MDP plan: 3.11 + 0.803 timed alone against a 3.18 plan.
    acc = account(3.18, {"rollouts": 3.11, "updates": 0.803}, prefix="plan_")
    assert acc["plan_rest_s"] is None
    np.testing.assert_allclose(acc["plan_parts_sum_s"], 3.913)
    np.testing.assert_allclose(acc["plan_parts_over_total"], 3.913 / 3.18)


def test_timed_together_is_round_robin(monkeypatch):
    calls = []
    monkeypatch.setattr(timing, "compile_fn", lambda fn, *example: (fn, 0.25))

    def fn(name):
        return lambda i: calls.append((name, i))

    out = timing.timed_together({"whole": (fn("whole"), [(0,), (1,), (2,)]),
                                 "piece": (fn("piece"), [(0,), (1,), (2,)])})  # fmt: skip
    assert calls == [("whole", 0), ("piece", 0), ("whole", 1), ("piece", 1), ("whole", 2),
                     ("piece", 2)]  # fmt: skip
    assert set(out) == {"whole", "piece"}
    assert out["piece"]["compile_s"] == 0.25 and len(out["piece"]["runs_s"]) == 3
    assert out["piece"]["median_s"] == sorted(out["piece"]["runs_s"])[1]
    with pytest.raises(ValueError, match="equally many"):
        timing.timed_together({"a": (fn("a"), [(0,)]), "b": (fn("b"), [(0,), (1,)])})


def _entry(dpt_s, hip_s, worst_compile, hundred_s, plan_s=None, rollouts_s=0.1, updates_s=0.2):
    plan_s = hip_s / 11 if plan_s is None else plan_s
    dpt = {"total_s": dpt_s, "num_updates": 10, "latent_inference_s": 0.5 * dpt_s,
           "acting_s": 0.1, "environment_s": 0.1}
    dpt.update(account(dpt_s, {"a": 0.5 * dpt_s, "b": 0.1, "c": 0.1}))
    hip = {"total_s": hip_s, "num_plans": 11, "plan_s_per_plan": plan_s, "planning_s": 11 * plan_s,
           "bnn_rollouts_s_per_plan": rollouts_s, "ddqn_updates_per_plan": 5,
           "ddqn_updates_s_per_plan": updates_s, "latent_inference_s": 0.5 * dpt_s}
    hip.update(account(hip_s, {"p": 11 * plan_s, "l": 0.5 * dpt_s}))
    hip.update(account(plan_s, {"r": rollouts_s, "u": updates_s}, prefix="plan_"))
    return {
        "DPT_s": dpt_s, "HiP-MDP_s": hip_s, "PCA_s": 0.01, "HiP-MDP_over_DPT": hip_s / dpt_s,
        "compile_s": {"DPT": 1.0, "HiP-MDP": worst_compile},
        "breakdown": {"DPT": dpt, "HiP-MDP": hip},
        "scaling": {m: {"100": {"total_s": hundred_s, "per_instance_s": hundred_s / 100}}
                    for m in ("DPT", "PCA")},
        "schedule": {"hipmdp_simulated_episodes": 500},
        "artifacts": {"budget": "default", "trained_stages": []},
    }


def test_report_and_targets_from_given_numbers(tmp_path, monkeypatch, capsys):
    entries = {
        "hiv": _entry(1.5, 15.0, 12.0, 11.0),
        # The numbers: pieces timed alone exceeding their wholes.
        "navigation": _entry(5.0, 34.5, 31.0, 3.0, plan_s=3.18, rollouts_s=3.11, updates_s=0.803),
    }
    monkeypatch.setattr(bench, "run_domain", lambda name, args, log: entries[name])
    out = tmp_path / "b.json"
    assert bench.main(["--domains", "hiv,navigation", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["quick"] is False and doc["repeats"] == 3 and doc["hipmdp_repeats"] == 3
    assert doc["domains"] == entries
    assert doc["targets"] == {
        "hiv.HiP-MDP_over_DPT>=8": True,
        "hiv.max_compile_s<=30": True,
        "navigation.HiP-MDP_over_DPT>=8": False,  # 6.9x
        "navigation.max_compile_s<=30": False,  # 31 s
        "hiv.DPT_s<=2": True,
        "hiv.DPT_100_instances_s<=10": False,  # 11 s
    }
    printed = capsys.readouterr().out
    assert "| hiv | 1.5 | 15 | 0.01 | - | 10.0x | 500 |" in printed  # robust: untimed
    assert "- navigation: HiP-MDP 31.0, DPT 1.0" in printed
    assert "| hiv | DPT | 11 (0.11) |" in printed
    _assert_no_negative_printed(printed)
    assert (
        "- hiv: DPT 1.5; pieces timed alone: latent inference 0.75 (10 x refit_latent) + "
        "acting 0.1 + environment 0.1 = 0.95 (63% of the whole), rest 0.55 (scan and buffer)"
        in printed
    )
    assert (
        "  HiP-MDP 34.5; pieces timed alone: 11 plans x 3.18 = 35 + latent inference 2.5 = "
        "37.5 (109% of the whole), more than the whole: no rest derived" in printed
    )
    assert (
        "  one plan 3.18; pieces timed alone: BNN rollouts 3.11 + 5 DDQN updates 0.803 = "
        "3.91 (123% of the whole), more than the whole: no rest derived" in printed
    )
