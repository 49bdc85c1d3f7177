"""Smoke test of ``python -m benchmarks.envs``: it runs and writes the documented JSON schema."""

from __future__ import annotations

import json

from benchmarks import envs


def test_quick_benchmark_writes_schema(tmp_path, capsys):
    out = tmp_path / "sub" / "envs.json"
    envs.main(["--quick", "--sizes", "2", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == "envs" and doc["quick"] is True
    assert set(doc["results"]) == {"hiv", "acrobot"}
    for res in doc["results"].values():
        assert res["peer"]["decisions_per_s"] > 0 and res["peer"]["name"]
        (row,) = res["jax"]
        assert row["instances"] == 2
        assert row["decisions_per_s"] > 0 and row["compile_s"] >= 0 and row["run_s"] > 0
        assert row["speedup_vs_peer"] == row["decisions_per_s"] / res["peer"]["decisions_per_s"]
    assert doc["machine"]["cpu_count"] >= 1 and doc["machine"]["platform"]
    assert {"jax", "numpy", "scipy", "gymnasium"} <= set(doc["versions"])
    assert "decisions/s" in capsys.readouterr().out
