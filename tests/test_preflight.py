"""The experts' pre-flight check: returns against plain loops on probe instances whose best
constant action and optimal policy are known, the stop before the BNN with the experts kept,
``force``, and the CLI's one-line stop (exit status 5) on a gymnax MountainCar family given 200
transitions per expert."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import probe_envs as pe
import pytest

from dpt_jax.artifacts import StageCache
from dpt_jax.envs.core import stack_trees
from dpt_jax.learn import ddqn
from dpt_jax.transfer import batch, methods, pipeline, preflight
from dpt_jax.transfer.config import BatchConfig, TransferConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.keys import preflight_key, stage_keys
from dpt_jax.transfer.pipeline import run

ROOT = Path(__file__).resolve().parents[1]
CFG = ddqn.DDQNConfig(hidden=(3,), num_episodes=4, batch_size=4, learning_starts=2,
                      train_every=1, updates_per_block=2, buffer_capacity=64)


def _domain(*instances: pe.ProbeParams) -> Domain:
    params = stack_trees(list(instances))
    names = tuple(f"probe_{i}" for i in range(len(instances)))
    return Domain("probe", pe.TabularProbe(), params, names, params, names, None)


def _tabular_q(tables: list[np.ndarray]) -> dict:
    """Q-networks (hidden (3,), identity first layer on the one-hot state) whose Q(s, a) is the
    given (3, 3) table: their greedy policy is the table's argmax per state."""
    net = ddqn.QNetwork(CFG.hidden, pe.NUM_ACTIONS).init(jax.random.key(0), jnp.zeros(3))
    one = lambda t: {"params": {  # noqa: E731
        "hidden_0": {"kernel": jnp.eye(3), "bias": jnp.zeros(3)},
        "q_head": {"kernel": jnp.asarray(t, jnp.float32), "bias": jnp.zeros(3)},
    }}
    assert jax.tree_util.tree_structure(one(tables[0])) == jax.tree_util.tree_structure(net)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *[one(t) for t in tables])


# action_chain: the optimal policy (2 then 0) earns 1.5; the best constant action (0) earns 1.0.
OPTIMAL = np.array([[0, 0, 1], [1, 0, 0], [0, 0, 0]], np.float32)
# one_step_action_reward((1, 0, -1)) played with action 2: -1, below every reference.
WORST = np.array([[0, 0, 1], [0, 0, 0], [0, 0, 0]], np.float32)
# ... and played with action 0: +1, the best constant action's return, which is not beating it.
FIRST = np.array([[1, 0, 0], [0, 0, 0], [0, 0, 0]], np.float32)


def test_returns_match_plain_loops_and_learned_needs_both_references():
    domain = _domain(pe.action_chain(), pe.one_step_action_reward((1.0, 0.0, -1.0)))
    key = jax.random.key(3)
    report = preflight.check_experts(domain, _tabular_q([OPTIMAL, WORST]), CFG, key, episodes=4)
    np.testing.assert_allclose(report.greedy, [1.5, -1.0], rtol=1e-6)
    np.testing.assert_allclose(report.best_constant, [1.0, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(report.best_constant_action, [0, 0])
    np.testing.assert_array_equal(report.learned, [True, False])
    # random actions: each episode again, one by one, with the check's keys
    _, k_random, _ = jax.random.split(key, 3)
    keys = jax.random.split(k_random, 2 * 4).reshape(2, 4)
    episode = jax.jit(methods.random_method(domain.env))
    for i in range(2):
        p = jax.tree_util.tree_map(lambda x, i=i: x[i], domain.train_params)
        loop = [float(episode(None, keys[i, e], p).episode_return) for e in range(4)]
        assert report.random[i] == pytest.approx(np.mean(loop), rel=1e-6)
    doc = report.to_json()
    assert doc["learned"] == 1 and [r["learned"] for r in doc["instances"]] == [True, False]
    preflight.require_learned(report)  # one expert learned: no stop


def test_no_expert_beats_the_best_constant_action_stops_with_a_one_line_message():
    # A one-step instance: no policy beats the best constant action, whatever it learned.
    domain = _domain(pe.one_step_action_reward((1.0, 0.0, -1.0)))
    report = preflight.check_experts(domain, _tabular_q([FIRST]), CFG, jax.random.key(0))
    assert report.greedy[0] == pytest.approx(report.best_constant[0]) == 1.0  # ties do not count
    with pytest.raises(preflight.ExpertsDidNotLearn, match=r"0 of 1 experts.*--force") as err:
        preflight.require_learned(report, "--expert-episodes (now 4)")
    assert "\n" not in str(err.value) and "--expert-episodes (now 4)" in str(err.value)


def test_pipeline_stops_before_the_bnn_with_the_experts_kept_and_force_goes_on(
    tmp_path, monkeypatch
):
    domain = _domain(pe.one_step_action_reward((1.0, 0.0, -1.0)))
    config = TransferConfig(batch=BatchConfig(ddqn=CFG, bnn_max_transitions=8))
    logged: list[str] = []
    with pytest.raises(preflight.ExpertsDidNotLearn):
        run(domain, config, seed=0, cache=StageCache(tmp_path), log=logged.append)
    stages = {p.name.split("-")[0] for p in tmp_path.glob("*.json")}
    assert stages == {"experts", "preflight"}, stages  # checkpointed; nothing after them ran
    assert any(m.startswith("pre-flight: 0 of 1") for m in logged)
    # force: the same experts (reloaded), a warning, and the batch phase goes on past the check
    logged.clear()
    real = batch.train_batch

    class PastTheCheck(Exception):
        pass

    def past_the_check(*args):  # the pipeline's train_batch, stopped once its check returned
        *head, check = args

        def then_stop(experts):
            check(experts)
            raise PastTheCheck

        return real(*head, after_experts=then_stop)

    monkeypatch.setattr(pipeline, "train_batch", past_the_check)
    with pytest.raises(PastTheCheck):
        run(domain, config, seed=0, cache=StageCache(tmp_path), log=logged.append, force=True)
    assert any(m.startswith("WARNING: no expert learned") for m in logged), logged
    # the check's key is its own branch: the stages' keys are those of a run without it
    assert not np.array_equal(
        jax.random.key_data(preflight_key(stage_keys(0).batch)),
        jax.random.key_data(stage_keys(0).batch.experts),
    )


def test_cli_stops_after_the_experts_in_one_line_with_status_5(tmp_path):
    pytest.importorskip("gymnax")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    out = tmp_path / "mountaincar"
    # MountainCar's reward is -1 a step until the goal: 200 transitions (one episode) miss it,
    # so greedy, random and constant all score -200 (a CartPole net at init already beats random).
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.gymnax", "--env", "MountainCar-v0", "--vary",
         "gravity=0.1", "--expert-steps", "200", "--out", str(out), "--no-progress"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 5, proc.stderr[-3000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert "no expert learned" in lines[0] and "--expert-steps (now 200)" in lines[0]
    assert "--force" in lines[0]
    assert any(out.glob("artifacts/experts-*")) and not any(out.glob("artifacts/bnn-*"))
    assert not (out / "results.json").exists()
