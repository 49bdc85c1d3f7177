"""``--set PATH=VALUE``: every leaf of TransferConfig at any depth, parsed by its type, with
one-line errors; the budget flags are aliases of leaves; the scaling study takes it too."""

from __future__ import annotations

import pytest

from experiments import navigation as nav_exp
from experiments import overrides, runner
from experiments.cli import CLIError
from experiments.scaling import study


def _config(*sets: str, **flags):
    argv = [a for s in sets for a in ("--set", s)]
    args, _ = runner.parse_args(nav_exp.SPEC, argv)
    return runner.config_for(nav_exp.SPEC, False, None, set_leaves=args.overrides, **flags)


def test_set_reaches_every_depth_and_parses_by_type():
    cfg = _config(
        "batch.ddqn.num_episodes=7", "eval.infer_multistart=false", "batch.ddqn.hidden=64,32",
        "eval.infer_learning_rate=0.01", "eval.infer_num_samples=none", "oracle.starts=expert",
        "eval.hipmdp_ddqn.loss=mse", "batch.expert_rollout_epsilon=0.25",
    )
    assert cfg.batch.ddqn.num_episodes == 7 and cfg.eval.infer_multistart is False
    assert cfg.batch.ddqn.hidden == (64, 32) and cfg.eval.infer_learning_rate == 0.01
    assert cfg.eval.infer_num_samples is None and cfg.oracle.starts == ("expert",)
    assert cfg.eval.hipmdp_ddqn.loss == "mse" and cfg.batch.expert_rollout_epsilon == 0.25
    base = nav_exp.SPEC.config
    assert cfg.batch.bnn == base.batch.bnn and cfg.eval.update_every == base.eval.update_every


def test_budget_flags_are_aliases_of_leaves():
    assert _config(runs=3) == _config("eval.num_runs=3")
    assert _config(hipmdp_episodes=4) == _config("eval.hipmdp_ddqn.num_episodes=4")
    assert _config(expert_episodes=9) == _config(
        "batch.ddqn.num_episodes=9", "batch.ddqn.num_steps=0", "batch.ddqn.eps_anneal_steps=0"
    )
    assert _config("eval.num_runs=4", runs=3).eval.num_runs == 4  # --set comes last


@pytest.mark.parametrize(("text", "needle"), [
    ("eval.infer_multistart=maybe", "expected true or false"),
    ("eval.num_runs=x", "expected int"),
    ("eval.num_runs=0", "eval.num_runs must be an integer in [1"),
    ("batch.ddqn=3", "a group, set its fields"),
    ("batch.nope=1", "batch has the fields ddqn, bnn"),
    ("evals.num_runs=1", "the configuration has the fields batch, eval, oracle"),
    ("eval.num_runs.x=1", "eval.num_runs is a value"),
    ("eval.infer_steps", "expected PATH=VALUE"),
    ("eval.hipmdp_ddqn.num_steps=5", "must be 0"),
])
def test_bad_sets_are_one_line_errors(text, needle):
    with pytest.raises(CLIError) as err:
        _config(text)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_parse_value_by_annotation():
    assert overrides.parse_value("yes", bool, "p") is True
    assert overrides.parse_value("(8, 4)", tuple[int, ...], "p") == (8, 4)
    assert overrides.parse_value("None", float | None, "p") is None
    assert overrides.parse_value("2", int | None, "p") == 2


def test_scaling_study_takes_set_and_refuses_a_bad_one():
    s = study.parse_args(["--num-train", "10", "--set", "eval.infer_steps=0"])
    assert s.config(10).eval.infer_steps == 0
    with pytest.raises(CLIError, match="batch.ddqn.nope"):
        study.parse_args(["--num-train", "10", "--set", "batch.ddqn.nope=1"])
