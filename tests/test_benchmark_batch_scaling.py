"""``python -m benchmarks.batch_scaling``: its per-instance ratio, the HIV budgets it times, its CLI
errors, and (slow) a quick run that writes the documented JSON schema."""

from __future__ import annotations

import json

import pytest

from benchmarks import batch_scaling
from dpt_jax.transfer import families


def test_per_instance_ratio_is_against_the_smallest_batch():
    rows = [{"num_train": 10, "t": 2.0}, {"num_train": 20, "t": 4.0}, {"num_train": 40, "t": 12.0}]
    batch_scaling._relative(rows, "t")
    assert [r["per_instance_vs_first"] for r in rows] == pytest.approx([1.0, 1.0, 1.5])


def test_times_the_hiv_experiments_budgets():
    assert batch_scaling.hiv_batch(False).ddqn == families.HIV_EXPERT_DDQN
    assert batch_scaling.hiv_batch(False).bnn.num_alternations == 40
    quick = batch_scaling.hiv_batch(True)
    assert quick.ddqn.num_episodes < families.HIV_EXPERT_DDQN.num_episodes
    assert quick.bnn.num_alternations < 40


@pytest.mark.parametrize(
    "argv", [["--num-train", "0,10"], ["--num-train", "ten"], ["--episodes", "0"]]
)
def test_bad_arguments_exit_with_one_line(argv, capsys):
    assert batch_scaling.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: argument {argv[0]}") and err.count("\n") == 1


@pytest.mark.slow
def test_quick_run_writes_schema(tmp_path, capsys):
    out = tmp_path / "sub" / "batch_scaling.json"
    argv = ["--quick", "--num-train", "1,2", "--episodes", "1", "--out", str(out)]
    assert batch_scaling.main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["benchmark"] == "batch_scaling" and doc["quick"] is True
    for section in ("experts", "bnn"):
        assert [r["num_train"] for r in doc[section]] == [1, 2]
        assert doc[section][0]["per_instance_vs_first"] == 1.0
    for row in doc["experts"]:
        assert row["run_s"] > 0 and row["compile_s"] > 0 and row["ms_per_instance_episode"] > 0
    for row in doc["bnn"]:
        assert row["s_per_alternation"] > 0 and row["compile_s"] > 0
    assert "ms/inst-ep" in capsys.readouterr().out
