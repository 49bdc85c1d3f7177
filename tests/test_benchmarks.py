"""Each benchmark runs as a program (``python -m benchmarks.<name>`` in a subprocess, on a tiny
setting) and writes its JSON; the environments' vmapped instances each step with their own
parameters; the compile log is read by function."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from benchmarks import compile_counts, envs
from dpt_jax.envs import acrobot
from dpt_jax.transfer.config import TransferConfig
from experiments import overrides

ROOT = Path(__file__).resolve().parents[1]
TINY_SET = [  # budgets cut to seconds, through --set as a user would
    "batch.ddqn.hidden=16", "batch.ddqn.num_episodes=2", "batch.ddqn.buffer_capacity=500",
    "batch.bnn.hidden=8", "batch.bnn.latent_dim=2", "batch.bnn.num_samples=2",
    "batch.bnn.num_alternations=1", "batch.bnn.posterior_steps=5", "batch.bnn.latent_steps=5",
    "batch.policy.hidden=8", "batch.policy.num_steps=10", "batch.expert_rollout_episodes=1",
    "batch.bnn_max_transitions=200", "eval.update_every=5", "eval.max_updates=3",
    "eval.epsilon=0.1", "eval.infer_steps=2", "eval.hipmdp_model_samples=2",
    "eval.hipmdp_ddqn.hidden=16", "eval.hipmdp_ddqn.num_episodes=1",
    "eval.hipmdp_ddqn.buffer_capacity=300",
]
TINY = overrides.apply(TransferConfig(), [overrides.pair(s) for s in TINY_SET])
"""The same budgets as a configuration (tests/test_registry.py)."""


def program(name: str, tmp_path: Path, *argv: str) -> dict:
    """``python -m benchmarks.<name> *argv --out FILE`` from the clone: its JSON."""
    out = tmp_path / "sub" / f"{name}.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *argv, "--out", str(out)],
                          cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == name and doc["machine"]["cpu_count"] >= 1
    assert doc["versions"]["jax"] == jax.__version__ and doc["rows"]
    assert f"wrote {out}" in proc.stdout
    return doc


@pytest.mark.pipeline
def test_each_instance_steps_with_its_own_parameters():
    env = acrobot.Acrobot()
    run = jax.jit(envs.random_decisions(env, 20))
    keys = jax.numpy.stack([jax.random.key(0)] * 2)  # the same key for both instances
    two = env.sample_params(jax.random.key(1), 2)
    same = jax.tree_util.tree_map(lambda x: x[:1].repeat(2, axis=0), two)
    totals, twins = np.asarray(run(keys, two)), np.asarray(run(keys, same))
    assert np.all(np.isfinite(totals)) and totals[0] != totals[1]
    assert twins[0] == twins[1] == totals[0]


@pytest.mark.pipeline
def test_envs_against_their_peers(tmp_path):
    doc = program("envs", tmp_path, "--quick", "--sizes", "2")
    rows = doc["rows"]
    peers = [r for r in rows if r["compile_s"] is None]
    assert [r["family"] for r in peers] == ["hiv", "acrobot"]
    assert "vode" in peers[0]["impl"] and "gymnasium" in peers[1]["impl"]
    jax_rows = [r for r in rows if r["compile_s"] is not None]
    assert len(jax_rows) == 3 and all(r["instances"] == 2 for r in jax_rows)
    assert all(r["compile_s"] > 0 and r["decisions_per_s"] > 0 and r["speedup"] > 0
               for r in jax_rows)


@pytest.mark.slow
def test_learners_against_the_batch_size(tmp_path):
    doc = program("learners", tmp_path, "--quick", "--num-train", "1,2", "--episodes", "1")
    rows = doc["rows"]
    assert [(r["section"], r["N"]) for r in rows] == [
        (s, n) for n in (1, 2) for s in ("experts", "bnn_fit", "infer_latent")]
    assert all(r["run_s"] > 0 and r["compile_s"] > 0 for r in rows)
    assert [r["per_instance_vs_first"] for r in rows[:3]] == [1.0, 1.0, 1.0]
    assert rows[0]["updates_per_s"] > 0


@pytest.mark.pipeline
def test_dpt_against_hipmdp_on_tiny_budgets(tmp_path):
    argv = ["--quick", "--domains", "navigation", "--repeats", "1", "--scaling", "1,2",
            "--artifacts-root", str(tmp_path / "runs")]
    doc = program("dpt_vs_hipmdp", tmp_path, *argv, *(a for s in TINY_SET for a in ("--set", s)))
    nav = doc["domains"]["navigation"]
    # navigation: 100 steps, an update every 5 for at most 3: 3 re-fits, 4 HiP-MDP plans
    assert nav["num_updates"] == 3 and nav["num_plans"] == 4
    assert nav["hipmdp_simulated_episodes"] == 1 and nav["loaded_stages"] == []
    assert set(nav["trained_stages"]) >= {"experts", "bnn", "distill", "pca"}
    assert Path(nav["artifacts"]) == tmp_path / "runs" / "navigation-quick" / "artifacts"
    timed = {(r["timed"], r["instances"]): r for r in doc["rows"]}
    assert set(timed) == {("DPT", 1), ("DPT: 3 latent re-fits", 1), ("HiP-MDP", 1),
                          ("HiP-MDP: 1 of 4 plans", 1), ("PCA", 1), ("robust", 1),
                          ("DPT, vmapped", 1), ("DPT, vmapped", 2), ("PCA, vmapped", 1),
                          ("PCA, vmapped", 2)}
    assert all(r["median_s"] > 0 and r["compile_s"] > 0 for r in doc["rows"])
    assert timed[("DPT", 1)]["over_DPT"] == 1.0
    plan, hip = timed[("HiP-MDP: 1 of 4 plans", 1)], timed[("HiP-MDP", 1)]
    assert plan["of_episode"] == pytest.approx(4 * plan["median_s"] / hip["median_s"])


def test_compile_log_is_read_by_function(tmp_path):
    """A tiny module compiling one named function for two shapes: two compiles of it."""
    (tmp_path / "tiny.py").write_text(
        "import jax, jax.numpy as jnp\n"
        "def dpt_episode(x):\n    return x * 2\n"
        "f = jax.jit(dpt_episode)\n"
        "f(jnp.ones(2)); f(jnp.ones(3)); f(jnp.ones(3))\n"
    )
    out = compile_counts.count(tmp_path, "tiny", [])
    assert out["dpt_episode"] == 2 and out["by_function"]["dpt_episode"]["count"] == 2
    assert out["compiles"] >= 2 and out["compile_s"] > 0


@pytest.mark.slow
def test_compile_counts_and_determinism_programs(tmp_path):
    counts = program("compile_counts", tmp_path, "--quick", "--domain", "navigation")
    assert counts["rows"][0]["run"] == "current" and counts["rows"][0]["dpt_episode"] >= 1
    det = program("determinism", tmp_path, "--settings", "host")
    assert set(det["rows"][0].values()) >= {"identical"}  # against itself
