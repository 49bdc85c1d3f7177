"""``python -m benchmarks.batch_scaling``: its per-instance ratio, its CLI errors, and (slow) a
quick run that writes the documented JSON schema."""

from __future__ import annotations

import json

import pytest

from benchmarks import batch_scaling


def test_per_instance_ratio_is_against_the_smallest_batch():
    rows = [{"num_train": 10, "t": 2.0}, {"num_train": 20, "t": 4.0}, {"num_train": 40, "t": 12.0}]
    batch_scaling._relative(rows, "t")
    assert [r["per_instance_vs_first"] for r in rows] == pytest.approx([1.0, 1.0, 1.5])


@pytest.mark.parametrize(
    "argv", [["--num-train", "0,10"], ["--num-train", "ten"], ["--episodes", "0"]]
)
def test_bad_arguments_exit_with_one_line(argv, capsys):
    with pytest.raises(SystemExit) as err:
        batch_scaling.main(argv)
    assert err.value.code == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert "must be" in message and "Traceback" not in message


@pytest.mark.slow
def test_quick_run_writes_schema(tmp_path, capsys):
    out = tmp_path / "sub" / "batch_scaling.json"
    batch_scaling.main(["--quick", "--num-train", "1,2", "--episodes", "1", "--out", str(out)])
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
