"""``python -m benchmarks.dpt_vs_hipmdp``: a tiny navigation run end to end (slow: it trains and
compiles about twenty functions), its JSON schema, the schedule counts it reports and artifacts the
experiment runner's key derivation finds; and, fast, the report and targets from given numbers."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from benchmarks import dpt_vs_hipmdp as bench
from dpt_jax.artifacts import StageCache
from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.training import train_batch
from experiments import navigation as nav_exp


def _tiny(quick: bool) -> TransferConfig:
    return TransferConfig(
        ddqn=DDQNConfig(hidden=(16,), num_episodes=2, buffer_capacity=500),
        bnn=BNNConfig(
            hidden=(8,),
            latent_dim=2,
            num_samples=2,
            num_alternations=1,
            posterior_steps=5,
            latent_steps=5,
        ),
        policy=PolicyConfig(hidden=(8,), num_steps=10),
        expert_rollout_episodes=1,
        bnn_max_transitions=200,
        update_every=5,
        max_updates=3,
        test_epsilon=0.1,
        infer_steps=2,
        hipmdp_ddqn=DDQNConfig(hidden=(16,), num_episodes=1, buffer_capacity=300),
        hipmdp_model_samples=2,
    )


class _NoTraining(StageCache):
    def run(self, name, config, compute, template):
        def refuse():
            raise AssertionError(f"stage {name} was not checkpointed where the runner looks")

        return super().run(name, config, refuse, template)


@pytest.mark.slow
def test_quick_navigation_json_schema(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(nav_exp, "SPEC", dataclasses.replace(nav_exp.SPEC, config=_tiny))
    out = tmp_path / "bench.json"
    root = tmp_path / "runs"
    argv = ["--quick", "--domains", "navigation", "--repeats", "1", "--scaling", "1,2"]
    assert bench.main(argv + ["--out", str(out), "--artifacts-root", str(root)]) == 0
    doc = json.loads(out.read_text())
    assert set(doc) >= {"domains", "quick", "machine", "versions"}
    assert doc["quick"] is True and list(doc["domains"]) == ["navigation"]
    assert doc["machine"]["cpu_count"] >= 1 and doc["versions"]["jax"] == jax.__version__
    d = doc["domains"]["navigation"]
    for m in ("DPT_s", "HiP-MDP_s", "PCA_s"):
        assert math.isfinite(d[m]) and d[m] > 0, m
    np.testing.assert_allclose(d["HiP-MDP_over_DPT"], d["HiP-MDP_s"] / d["DPT_s"])
    assert {"DPT", "HiP-MDP", "PCA", "HiP-MDP.plan", "scaling.DPT.2"} <= set(d["compile_s"])
    assert all(v > 0 for v in d["compile_s"].values())

    # Navigation: 100 steps, an update every 5 for at most 3 updates; one plan before acting.
    b = d["breakdown"]
    assert b["DPT"]["num_updates"] == 3 and b["HiP-MDP"]["num_plans"] == 4
    # 1 simulated episode x ceil(100 / train_every 10) blocks x 5 updates per block.
    assert b["HiP-MDP"]["ddqn_updates_per_plan"] == 50
    for k in ("latent_inference_s", "acting_s"):
        assert b["DPT"][k] > 0, k
    np.testing.assert_allclose(
        b["DPT"]["other_s"],
        b["DPT"]["total_s"]
        - b["DPT"]["latent_inference_s"]
        - b["DPT"]["acting_s"]
        - b["DPT"]["environment_s"],
        rtol=1e-6,
    )
    np.testing.assert_allclose(b["HiP-MDP"]["planning_s"], 4 * b["HiP-MDP"]["plan_s_per_plan"])
    for m in ("DPT", "PCA"):
        assert set(d["scaling"][m]) == {"1", "2"}
        s2 = d["scaling"][m]["2"]
        np.testing.assert_allclose(s2["per_instance_s"], s2["total_s"] / 2)

    art = d["artifacts"]
    assert art["budget"] == "quick" and art["loaded_stages"] == []
    assert art["trained_stages"] == ["experts", "bnn", "distill", "pca"]
    assert d["schedule"]["hipmdp_simulated_episodes"] == 1
    printed = capsys.readouterr().out
    assert "paper DPT" in printed and "| navigation |" in printed

    # The artifacts are where `python -m experiments.navigation --quick --out ROOT/navigation`
    # (seed 0: key(0) split in 3, the first for the batch phase) would look for them.
    batch_key = jax.random.split(jax.random.key(0), 3)[0]
    spec = nav_exp.SPEC
    train_batch(
        spec.build_domain(None, None),
        batch_key,
        spec.config(True),
        _NoTraining(root / "navigation" / "artifacts"),
    )


@pytest.mark.parametrize(
    "argv",
    [["--domains", "mars"], ["--repeats", "0"], ["--scaling", "1,x"], ["--hipmdp-episodes", "0"]],
)
def test_cli_errors(argv, capsys):
    assert bench.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


def test_seen_masks_match_the_episode_buffer():
    valid = np.ones(12, bool)
    valid[7] = False  # a faulty transition is never used
    masks = np.asarray(bench._seen_masks(jax.numpy.asarray(valid), 4, 3))
    want = np.zeros((3, 12), bool)
    for j in range(3):
        want[j, : 4 * (j + 1)] = True
    want[:, 7] = False
    np.testing.assert_array_equal(masks, want)


def _entry(dpt_s: float, hip_s: float, worst_compile: float, hundred_s: float) -> dict:
    return {
        "DPT_s": dpt_s,
        "HiP-MDP_s": hip_s,
        "PCA_s": 0.01,
        "HiP-MDP_over_DPT": hip_s / dpt_s,
        "compile_s": {"DPT": 1.0, "HiP-MDP": worst_compile},
        "breakdown": {
            "DPT": {
                "total_s": dpt_s,
                "num_updates": 10,
                "latent_inference_s": 0.5 * dpt_s,
                "acting_s": 0.1,
                "environment_s": 0.1,
                "other_s": 0.0,
            },
            "HiP-MDP": {
                "total_s": hip_s,
                "num_plans": 11,
                "plan_s_per_plan": hip_s / 11,
                "bnn_rollouts_s_per_plan": 0.1,
                "ddqn_updates_per_plan": 5,
                "ddqn_updates_s_per_plan": 0.2,
                "latent_inference_s": 0.5 * dpt_s,
                "other_s": 0.0,
            },
        },
        "scaling": {
            m: {"100": {"total_s": hundred_s, "per_instance_s": hundred_s / 100}}
            for m in ("DPT", "PCA")
        },
        "schedule": {"hipmdp_simulated_episodes": 500},
        "artifacts": {"budget": "default", "trained_stages": []},
    }


def test_report_and_targets_from_given_numbers(tmp_path, monkeypatch, capsys):
    entries = {"hiv": _entry(1.5, 15.0, 12.0, 11.0), "navigation": _entry(2.0, 10.0, 31.0, 3.0)}
    monkeypatch.setattr(bench, "run_domain", lambda name, args, log: entries[name])
    out = tmp_path / "b.json"
    assert bench.main(["--domains", "hiv,navigation", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["quick"] is False and doc["repeats"] == 3 and doc["hipmdp_repeats"] == 3
    assert doc["domains"] == entries
    assert doc["targets"] == {
        "hiv.HiP-MDP_over_DPT>=8": True,
        "hiv.max_compile_s<=30": True,
        "navigation.HiP-MDP_over_DPT>=8": False,  # 5x
        "navigation.max_compile_s<=30": False,  # 31 s
        "hiv.DPT_s<=2": True,
        "hiv.DPT_100_instances_s<=10": False,  # 11 s
    }
    printed = capsys.readouterr().out
    assert "| hiv | 1.5 | 15 | 0.01 | 10.0x | 500 |" in printed
    assert "- navigation: HiP-MDP 31.0, DPT 1.0" in printed
