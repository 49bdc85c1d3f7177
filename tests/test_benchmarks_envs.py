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
        for row in res["jax"]:
            assert row["instances"] == 2 and row["impl"]
            assert row["decisions_per_s"] > 0 and row["compile_s"] >= 0 and row["run_s"] > 0
            speedup = row["decisions_per_s"] / res["peer"]["decisions_per_s"]
            assert row["speedup_vs_peer"] == speedup
    impls = [row["impl"] for row in doc["results"]["hiv"]["jax"]]
    assert len(impls) == 2 and "etdrk4" in impls[0] and "rk4" in impls[1]
    assert doc["machine"]["cpu_count"] >= 1 and doc["machine"]["platform"]
    assert {"jax", "numpy", "scipy", "gymnasium"} <= set(doc["versions"])
    assert "decisions/s" in capsys.readouterr().out
