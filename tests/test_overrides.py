"""``--set PATH=VALUE``, the one way to set a leaf: every depth, parsed by the leaf's type, the
convenience flags as aliases, ranges checked by the configuration; what a user sees of a bad
value is one line naming what was typed, and exit status 2."""

from __future__ import annotations

import pytest

from experiments import navigation as nav_exp
from experiments import runner
from experiments.scaling import driver, study


def _config(*argv: str):
    args, _ = runner.parse_args(nav_exp.SPEC, list(argv))
    return args.config


def _sets(*texts: str) -> list[str]:
    return [a for t in texts for a in ("--set", t)]


def test_set_reaches_every_depth_and_parses_by_type():
    cfg = _config(*_sets(
        "batch.ddqn.num_episodes=7", "eval.infer_multistart=false", "batch.ddqn.hidden=64,32",
        "eval.infer_learning_rate=0.01", "eval.infer_num_samples=none", "oracle.starts=expert",
        "eval.hipmdp_ddqn.loss=mse", "batch.expert_rollout_epsilon=0.25",
    ))
    assert cfg.batch.ddqn.num_episodes == 7 and cfg.eval.infer_multistart is False
    assert cfg.batch.ddqn.hidden == (64, 32) and cfg.eval.infer_learning_rate == 0.01
    assert cfg.eval.infer_num_samples is None and cfg.oracle.starts == ("expert",)
    assert cfg.eval.hipmdp_ddqn.loss == "mse" and cfg.batch.expert_rollout_epsilon == 0.25
    base = nav_exp.SPEC.config
    assert cfg.batch.bnn == base.batch.bnn and cfg.eval.update_every == base.eval.update_every


def test_convenience_flags_are_aliases_and_the_last_one_typed_wins():
    assert _config("--runs", "3") == _config(*_sets("eval.num_runs=3"))
    assert _config("--hipmdp-episodes", "4") == _config(*_sets("eval.hipmdp_ddqn.num_episodes=4"))
    assert _config("--expert-episodes", "9") == _config(*_sets(
        "batch.ddqn.num_episodes=9", "batch.ddqn.num_steps=0", "batch.ddqn.eps_anneal_steps=0"))
    assert _config("--expert-steps", "900").batch.ddqn.num_steps == 900
    assert _config(*_sets("eval.num_runs=4"), "--runs", "3").eval.num_runs == 3
    assert _config("--runs", "3", *_sets("eval.num_runs=4")).eval.num_runs == 4


@pytest.mark.parametrize(("argv", "needles"), [
    (["--set", "eval.infer_multistart=maybe"], ["eval.infer_multistart=maybe", "true or false"]),
    (["--set", "batch.ddqn.hidden=64,x"], ["batch.ddqn.hidden=64,x", "element 2", "'x'", "int"]),
    (["--set", "eval.num_runs=0"], ["eval.num_runs"]),
    (["--runs", "0"], ["--runs 0", "eval.num_runs"]),
    (["--expert-episodes", "x"], ["--expert-episodes x", "int"]),
    (["--set", "batch.ddqn=3"], ["batch.ddqn"]),
    (["--set", "batch.nope=1"], ["batch.nope"]),
    (["--set", "eval.infer_steps"], ["eval.infer_steps", "PATH=VALUE"]),
    (["--seeds", "0,,1"], ["0,,1", "empty"]),
    (["--panel-runs", "6"], ["--panel-runs 6", "eval.num_runs = 5"]),
])
def test_a_bad_value_is_one_line_naming_it_and_status_2(argv, needles, capsys, tmp_path):
    out = tmp_path / "out"
    assert runner.main(nav_exp.SPEC, [*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert all(n in err for n in needles), err
    assert not out.exists()  # refused before any work


def test_the_scaling_study_sets_leaves_the_same_way(capsys, tmp_path):
    s = study.parse_args(["--num-train", "10", "--set", "eval.infer_steps=0"])
    assert s.config(10).eval.infer_steps == 0 and s.runs == 1  # the study's own default
    assert study.parse_args(["--num-train", "10", "--runs", "3"]).runs == 3
    assert driver.main(["--num-train", "10", "--set", "batch.ddqn.nope=1",
                        "--out", str(tmp_path)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "batch.ddqn.nope" in err


def test_panel_runs_up_to_the_runs_are_accepted():
    args, _ = runner.parse_args(nav_exp.SPEC, ["--panel-runs", "7", "--runs", "7"])
    assert args.panel_runs == 7 and args.config.eval.num_runs == 7
