"""python -m experiments.variants: test-phase variants from a finished run's checkpoints."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dpt_jax.transfer.config import TransferConfig
from experiments import navigation as nav_exp
from experiments import variants
from experiments.cli import CLIError
from experiments.document import RESULTS_FORMAT
from experiments.runner import run_experiment

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["--quick", "--runs", "2"]
# three instances where navigation's default test set is its two training classes
INSTANCES = [{"name": "b1", "theta": 1}, {"name": "a0", "theta": 0}, {"name": "c1", "theta": 1}]


def test_parse_variant():
    assert variants.parse_variant("DPT") == ("DPT", "DPT", {})
    assert variants.parse_variant("snap=DPT,eval.infer_steps=0") == (
        "snap", "DPT", {"eval.infer_steps": "0"}
    )
    with pytest.raises(CLIError, match="unknown method 'DTP'"):
        variants.parse_variant("DTP")
    with pytest.raises(CLIError, match="unknown method 'oracle'"):  # not trained from checkpoints
        variants.parse_variant("oracle")
    with pytest.raises(CLIError, match="expected FIELD=VALUE"):
        variants.parse_variant("DPT,eval.infer_steps")
    base = TransferConfig()  # values are parsed by the leaf's type, as --set parses them
    with pytest.raises(CLIError, match="expected int"):
        variants._config_with(base, "DPT,eval.infer_steps=1+", {"eval.infer_steps": "1+"})
    cfg = variants._config_with(base, "t", {"eval.infer_multistart": "false",
                                            "batch.ddqn.num_episodes": "3"})
    assert cfg.eval.infer_multistart is False and cfg.batch.ddqn.num_episodes == 3


def test_the_test_instances_file_is_the_test_set(tmp_path):
    """``--test-instances FILE`` after ``--`` is the set the variants play (it was ignored: they
    played the default set)."""
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(INSTANCES))
    _, _, test_set = variants.experiment(["--experiment", "navigation", "--test-instances",
                                          str(path)])  # fmt: skip
    assert test_set.test_names == ("b1", "a0", "c1")
    np.testing.assert_array_equal(np.asarray(test_set.test_params.theta), [1, 0, 1])
    _, _, default = variants.experiment(["--experiment", "navigation"])
    assert default.num_test == 2 and default.test_names == default.train_names
    _, _, drawn = variants.experiment(["--experiment", "navigation", "--num-test", "4",
                                       "--test-seed", "777"])  # fmt: skip
    assert drawn.num_test == 4


def _fake_run(tmp_path: Path, seeds: tuple[int, ...]) -> Path:
    """A directory that looks like a finished ``--seeds`` run (no checkpoints: the errors come
    first)."""
    for seed in seeds:
        (tmp_path / "run" / f"seed_{seed}").mkdir(parents=True)
        (tmp_path / "run" / f"seed_{seed}" / "results.json").write_text("{}")
    return tmp_path / "run"


@pytest.mark.parametrize("argv, message", [
    (["--variant", "DTP"], "--variant 'DTP': unknown method 'DTP'"),
    (["--variant", "DPT", "--variant", "DPT"], "--variant: labels must differ"),
    (["--variant", "DPT", "--only-seeds", "0,0"], "--only-seeds: expected distinct integers"),
    (["--variant", "DPT", "--only-seeds", "0,3"], "--only-seeds: no finished run of seed(s) [3]"),
    (["--variant", "DPT", "--json", "nowhere/t.json"], "--json: nowhere is not a directory"),
    (["--variant", "DPT", "--", "--experiment", "nav"], "--experiment: expected one of gymnax"),
    (["--variant", "DPT", "--", "--experiment", "navigation", "--test-instances", "none.json"],
     "--test-instances: none.json does not exist"),
    (["--variant", "DPT", "--", "--experiment", "navigation", "--num-tests", "3"],
     "unrecognized arguments: --num-tests 3"),
    (["--variant", "DPT", "--", "--env", "CartPole-v1"], "--env and --vary are required"),
    (["--variant", "DPT,eval.no_such_field=1", "--", "--experiment", "navigation"],
     "--variant 'DPT,eval.no_such_field=1': eval.no_such_field: unknown config field"),
    (["--variant", "DPT,eval.infer_steps=-1", "--", "--experiment", "navigation"],
     "--variant 'DPT,eval.infer_steps=-1': "),
])
def test_errors_are_one_line_and_status_2(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    run_dir = _fake_run(tmp_path, (0, 1))
    argv = [str(run_dir), *argv]
    if "--" not in argv:
        argv += ["--", "--experiment", "navigation"]
    assert variants.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err, err


def test_a_directory_without_a_finished_run_is_refused(tmp_path, capsys):
    assert variants.main([str(tmp_path), "--variant", "DPT", "--", "--experiment",
                          "navigation"]) == 2  # fmt: skip
    assert capsys.readouterr().err == (f"error: {tmp_path}: no finished run (results.json, or "
                                       "seed_N/results.json)\n")  # fmt: skip


def test_a_run_of_another_results_format_is_refused(tmp_path, capsys):
    (tmp_path / "results.json").write_text(json.dumps({"seed": 0, "results_format": 99}))
    assert variants.main([str(tmp_path), "--variant", "DPT", "--", "--experiment",
                          "navigation"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err.startswith(
        f"error: {tmp_path / 'results.json'}: results format 99, expected {RESULTS_FORMAT} "
    )
    assert err.count("\n") == 1, err


@pytest.mark.pipeline
def test_the_module_is_the_command(tmp_path):
    """``python -m experiments.variants`` runs :func:`variants.main` (one subprocess: its JAX
    import is the cost)."""
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.variants", str(tmp_path), "--variant", "DTP"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.startswith("error: --variant 'DTP': unknown method") and \
        proc.stderr.count("\n") == 1, proc.stderr  # fmt: skip


@pytest.fixture(scope="module")
def nav_run(tmp_path_factory) -> Path:
    """A finished quick navigation ``--seeds 0`` run."""
    run_dir = tmp_path_factory.mktemp("variants") / "nav"
    run_experiment(nav_exp.SPEC, [*QUICK, "--out", str(run_dir), "--seeds", "0",
                                  "--no-progress"])  # fmt: skip
    return run_dir


@pytest.mark.slow
def test_variants_replay_the_run_on_its_own_test_set(nav_run, tmp_path):
    """On the run's own default set, the DPT variant plays the run's DPT episodes again, and a
    copy of a variant pairs with it at exactly zero."""
    out = tmp_path / "variants.json"
    assert variants.main([
        str(nav_run), "--variant", "DPT", "--variant", "again=DPT",
        "--variant", "snap=DPT,eval.infer_steps=0", "--json", str(out),
        "--", "--experiment", "navigation", *QUICK,
    ]) == 0
    table = json.loads(out.read_text())["table"]
    ran = json.loads((nav_run / "seed_0" / "results.json").read_text())
    np.testing.assert_allclose(table["DPT"]["returns"][0], ran["methods"]["DPT"]["returns"],
                               rtol=1e-5, atol=1e-4)  # fmt: skip
    assert table["again"]["returns"] == table["DPT"]["returns"]
    d = table["again"]["minus_first"]
    assert (d["mean"], d["wins"], d["losses"]) == (0.0, 0, 0)
    assert "minus_first" not in table["DPT"] and "minus_first" in table["snap"]
    for row in table.values():
        assert row["lo"] <= row["mean"] <= row["hi"]


@pytest.mark.slow
def test_variants_play_the_test_instances_file(nav_run, tmp_path):
    """``-- --test-instances FILE`` plays the file's instances: DPT's episodes are those of
    ``python -m experiments.navigation --test-instances FILE`` on the same checkpoints."""
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(INSTANCES))
    doc = variants.run([str(nav_run), "--variant", "DPT", "--variant", "robust", "--",
                        "--experiment", "navigation", *QUICK, "--test-instances", str(path)])
    assert doc["test_names"] == ["b1", "a0", "c1"]
    returns = np.asarray(doc["table"]["DPT"]["returns"])
    assert returns.shape == (1, 3, 2)  # seeds x the file's instances x runs
    other = tmp_path / "on_file"  # the experiment on the file, from a copy of the checkpoints
    shutil.copytree(nav_run / "seed_0" / "artifacts", other / "artifacts")
    ran = run_experiment(nav_exp.SPEC, [*QUICK, "--out", str(other), "--test-instances",
                                        str(path), "--no-progress"])  # fmt: skip
    np.testing.assert_allclose(returns[0], ran["methods"]["DPT"]["returns"], rtol=1e-5,
                               atol=1e-4)  # fmt: skip
    np.testing.assert_allclose(np.asarray(doc["table"]["robust"]["returns"][0]),
                               ran["methods"]["robust"]["returns"], rtol=1e-5, atol=1e-4)
