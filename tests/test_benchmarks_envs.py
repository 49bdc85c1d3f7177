"""``python -m benchmarks.envs``: each vmapped instance is stepped with its own parameters, and a
quick run writes the documented JSON schema."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from benchmarks import envs
from dpt_jax.envs import acrobot


@pytest.mark.pipeline
def test_each_instance_steps_with_its_own_parameters():
    env = acrobot.Acrobot()
    run = jax.jit(envs._jax_chunk(env, 20))
    key = jax.random.key(0)
    keys = jax.numpy.stack([key, key])  # the same key for both instances
    two = env.sample_params(jax.random.key(1), 2)
    same = jax.tree_util.tree_map(lambda x: x[:1].repeat(2, axis=0), two)
    totals, twins = np.asarray(run(keys, two)), np.asarray(run(keys, same))
    assert np.all(np.isfinite(totals)) and totals[0] != totals[1]
    assert twins[0] == twins[1] == totals[0]


def test_bad_sizes_exit_with_one_line(capsys):
    assert envs.main(["--sizes", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: argument --sizes") and err.count("\n") == 1


@pytest.mark.pipeline
def test_quick_benchmark_writes_schema(tmp_path, capsys):
    out = tmp_path / "sub" / "envs.json"
    assert envs.main(["--quick", "--sizes", "2", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == "envs" and doc["quick"] is True
    assert set(doc["results"]) == {"hiv", "acrobot"}
    for res in doc["results"].values():
        assert res["peer"]["decisions_per_s"] > 0 and res["peer"]["name"]
        for row in res["jax"]:
            assert row["instances"] == 2 and row["impl"]
            assert row["decisions_per_s"] > 0 and row["compile_s"] > 0 and row["run_s"] > 0
            assert row["speedup_vs_peer"] > 0
    impls = [row["impl"] for row in doc["results"]["hiv"]["jax"]]
    assert len(impls) == 2 and "etdrk4" in impls[0] and "rk4" in impls[1]
    assert doc["machine"]["cpu_count"] >= 1 and doc["machine"]["platform"]
    assert {"jax", "numpy", "scipy", "gymnasium"} <= set(doc["versions"])
    assert "decisions/s" in capsys.readouterr().out
