"""scripts/acting_on_runs.py: test-phase variants from a finished run's checkpoints."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import navigation as nav_exp
from experiments.runner import run_experiment

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("acting_on_runs", ROOT / "scripts" /
                                                  "acting_on_runs.py")  # fmt: skip
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_parse_variant():
    script = _script()
    assert script.parse_variant("DPT") == ("DPT", "DPT", {})
    assert script.parse_variant("snap=DPT,eval.infer_steps=0") == (
        "snap", "DPT", {"eval.infer_steps": 0}
    )
    with pytest.raises(SystemExit, match="unknown method"):
        script.parse_variant("DTP")
    with pytest.raises(SystemExit, match="expected FIELD=VALUE"):
        script.parse_variant("DPT,eval.infer_steps")


@pytest.mark.slow
def test_variants_replay_the_run_on_its_own_test_set(tmp_path):
    """On the run's own default set, the DPT variant plays the run's DPT episodes again, and a
    copy of a variant pairs with it at exactly zero."""
    run_dir = tmp_path / "nav"
    flags = ["--quick", "--runs", "2"]
    run_experiment(nav_exp.SPEC, [*flags, "--out", str(run_dir), "--seeds", "0",
                                  "--no-progress"])  # fmt: skip
    out = tmp_path / "variants.json"
    _script().main([
        str(run_dir), "--variant", "DPT", "--variant", "again=DPT",
        "--variant", "snap=DPT,eval.infer_steps=0", "--json", str(out),
        "--", "--experiment", "navigation", *flags,
    ])
    table = json.loads(out.read_text())["table"]
    ran = json.loads((run_dir / "seed_0" / "results.json").read_text())
    np.testing.assert_allclose(table["DPT"]["returns"][0], ran["methods"]["DPT"]["returns"],
                               rtol=1e-5, atol=1e-4)  # fmt: skip
    assert table["again"]["returns"] == table["DPT"]["returns"]
    d = table["again"]["minus_first"]
    assert (d["mean"], d["wins"], d["losses"]) == (0.0, 0, 0)
    assert "minus_first" not in table["DPT"] and "minus_first" in table["snap"]
    for row in table.values():
        assert row["lo"] <= row["mean"] <= row["hi"]
