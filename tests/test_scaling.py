"""The training batch's size: --num-train, the budget rule, and a quick scaling study end to end."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from dpt_jax.artifacts import config_key
from dpt_jax.envs import acrobot, hiv
from dpt_jax.transfer import batch
from dpt_jax.transfer.config import TransferConfig
from dpt_jax.transfer.families import (
    ACROBOT_SAMPLE_SEED,
    HIV_SAMPLE_SEED,
    acrobot_domain,
    hiv_domain,
)
from dpt_jax.transfer.keys import stage_keys
from experiments import hiv as hiv_exp
from experiments import runner

ROOT = Path(__file__).resolve().parents[1]


def _rows(params) -> np.ndarray:
    """(instances, fields) of a batch of parameters."""
    return np.stack([np.asarray(x) for x in jax.tree_util.tree_leaves(params)], axis=1)


def test_hiv_default_batch_is_the_papers_ten():
    env = hiv.HIV()
    draws = env.sample_params(jax.random.key(HIV_SAMPLE_SEED), 4)
    expected = np.concatenate([_rows(env.presets()), _rows(draws)])
    domain = hiv_domain()
    np.testing.assert_array_equal(_rows(domain.train_params), expected)
    assert domain.train_names == (*env.preset_names(), "sampled_0", "sampled_1", "sampled_2",
                                  "sampled_3")


def test_hiv_batches_are_nested_and_named_apart():
    small, big = hiv_domain(num_train=12), hiv_domain(num_train=30)
    np.testing.assert_array_equal(_rows(big.train_params)[:12], _rows(small.train_params))
    assert big.train_names[:12] == small.train_names
    assert len(set(big.train_names)) == 30
    assert len(np.unique(_rows(big.train_params), axis=0)) == 30  # every draw a new patient
    three = hiv_domain(num_train=3)
    assert three.train_names == tuple(hiv.HIV().preset_names()[:3])
    # the test patients never depend on the batch
    np.testing.assert_array_equal(_rows(small.test_params), _rows(hiv_domain().test_params))


def test_acrobot_batches_skip_the_test_presets():
    env = acrobot.Acrobot()
    presets = _rows(env.presets())
    default = acrobot_domain()
    np.testing.assert_array_equal(_rows(default.train_params), presets[:8])
    ten = acrobot_domain(num_train=10)
    rows = _rows(ten.train_params)
    np.testing.assert_array_equal(rows[:8], presets[:8])
    for test_row in presets[8:10]:  # presets 8 and 9 are the test instances
        assert not np.any(np.all(rows == test_row, axis=1))
    first = env.sample_params(jax.random.fold_in(jax.random.key(ACROBOT_SAMPLE_SEED), 0), 1)
    np.testing.assert_array_equal(rows[8], _rows(first)[0])
    assert ten.train_names[8:] == ("sampled_0", "sampled_1")
    np.testing.assert_array_equal(_rows(acrobot_domain(num_train=5).train_params), presets[:5])


@pytest.mark.parametrize(
    ("build", "n", "prior"),
    [(hiv_domain, 0, True), (acrobot_domain, -3, True), (acrobot_domain, 9, False),
     (hiv_domain, 7, False)],
)
def test_a_batch_below_one_or_beyond_the_presets_is_refused(build, n, prior):
    with pytest.raises(ValueError, match="num_train"):
        build(num_train=n, prior=prior)
    assert build(num_train=6, prior=False).num_train == 6


class _Recorder:
    """A cache that records the experts stage's key, then stops the batch phase."""

    class Stop(Exception):
        pass

    def __init__(self):
        self.keys = []

    def run(self, name, fn, *args, **aside):
        self.keys.append((name, config_key(list(args))))
        raise self.Stop


def test_checkpoint_keys_differ_per_batch_size():
    config = runner.config_for(hiv_exp.SPEC, True, None).batch
    keys = []
    for n in (6, 10, 11):
        rec = _Recorder()
        with pytest.raises(_Recorder.Stop):
            batch.train_batch(hiv_domain(num_train=n), config, stage_keys(0).batch, rec)
        keys.append(rec.keys[0])
    assert all(name == "experts" for name, _ in keys)
    assert len({k for _, k in keys}) == 3


def test_budget_rule_grows_whole_batch_budgets_only():
    base = hiv_exp.SPEC.config
    assert base.for_batch(10, 10) is base
    assert base.for_batch(4, 10) is base  # never shrinks
    big = base.for_batch(40, 10)
    assert big.batch.bnn_max_transitions == 4 * base.batch.bnn_max_transitions
    assert big.batch.policy.num_steps == 4 * base.batch.policy.num_steps
    assert big.batch.dagger_steps == 4 * base.batch.dagger_steps
    # per-instance budgets already grow with the batch
    for field in ("expert_rollout_episodes", "dagger_episodes", "ddqn", "bnn"):
        assert getattr(big.batch, field) == getattr(base.batch, field), field
    assert big.eval == base.eval and big.oracle == base.oracle
    assert dataclasses.replace(big.batch.policy, num_steps=5000) == base.batch.policy
    with pytest.raises(ValueError, match="num_train must be"):
        base.for_batch(0, 10)
    assert TransferConfig().for_batch(15, 10).batch.policy.num_steps == 7500


def test_fixed_policy_steps_keep_the_paper_batchs_distillation():
    study = _study("--fixed-policy-steps")
    base, grown = runner.config_for(hiv_exp.SPEC, False, None), study.config(40)
    assert grown.batch.policy == base.batch.policy
    assert grown.batch.dagger_steps == base.batch.dagger_steps
    assert grown.batch.bnn_max_transitions == 4 * base.batch.bnn_max_transitions
    assert grown.eval.num_runs == 1


def _study(*flags: str):
    from experiments.scaling.study import parse_args

    return parse_args(["--num-train", "10,40", "--out", "unused", *flags])


@pytest.mark.slow
def test_quick_scaling_study_sharded_over_two_cpu_devices(tmp_path):
    """``--shard`` on two (forced) CPU devices: every stage, the oracle and the panel sharded."""
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    out = tmp_path / "scaling"
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.scaling", "--domain", "hiv", "--quick",
         "--num-train", "3", "--num-test", "3", "--shard", "--out", str(out), "--no-progress"],
        capture_output=True, text=True, cwd=ROOT, env=env, timeout=1200,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    point = json.loads((out / "points" / "N3_seed0.json").read_text())
    for name, m in point["methods"].items():  # 3 instances padded to 4 on 2 devices, cut back
        assert np.asarray(m["returns"]).shape == (3, 1), name
        assert np.all(np.isfinite(m["returns"])), name
