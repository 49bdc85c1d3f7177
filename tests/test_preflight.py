"""The experts' pre-flight check: returns against plain loops on probe instances whose best
constant action and optimal policy are known, the margin of standard errors, untrained
experts on a family where no policy beats another stopped at three seeds, the stop before the
BNN with the experts kept, ``force``, and the CLI's one-line stop (exit status 5) on a gymnax
MountainCar family given 200 transitions per expert."""

from __future__ import annotations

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
from dpt_jax.transfer.experts import init_networks
from dpt_jax.transfer.keys import expert_keys, preflight_key, stage_keys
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


@pytest.mark.pipeline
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
    for i in range(2):
        assert report.random[i] == pytest.approx(np.mean(loop_returns(domain, keys, i)), rel=1e-6)
    # the optimal expert is deterministic (standard error 0) and beats random's mean by more
    # than random's own standard error over its 4 episodes
    np.testing.assert_array_equal(report.greedy_se, [0.0, 0.0])
    assert report.greedy[0] - report.random[0] > report.margin_random[0] > 0
    doc = report.to_json()
    assert doc["learned"] == 1 and [r["learned"] for r in doc["instances"]] == [True, False]
    assert doc["episodes"] == 4 and doc["instances"][0]["random_se"] == pytest.approx(
        np.std(loop_returns(domain, keys, 0), ddof=1) / 2, rel=1e-5)
    preflight.require_learned(report)  # one expert learned: no stop


def loop_returns(domain: Domain, keys: jax.Array, i: int) -> list[float]:
    """Random actions' returns on training instance ``i``, episode by episode."""
    episode = jax.jit(methods.random_method(domain.env))
    p = jax.tree_util.tree_map(lambda x: x[i], domain.train_params)
    return [float(episode(None, k, p).episode_return) for k in keys[i]]


def _report(greedy, random, const, se=(1.0, 1.0, 1.0)) -> preflight.ExpertPreflight:
    arr = lambda x: np.atleast_1d(np.asarray(x, dtype=float))  # noqa: E731
    return preflight.ExpertPreflight(
        names=("a",), greedy=arr(greedy), random=arr(random), best_constant=arr(const),
        best_constant_action=np.array([0]), greedy_se=arr(se[0]), random_se=arr(se[1]),
        best_constant_se=arr(se[2]), constant_faulted=np.zeros((1, 2), bool),
    )


def test_learned_needs_the_standard_error_of_each_difference():
    # standard errors 1 and 1: the difference's is sqrt(2) = 1.414
    assert not _report(11.4, 10.0, 0.0).learned[0]  # beats random's mean by 1.4 < 1.414
    assert _report(11.5, 10.0, 0.0).learned[0]
    assert not _report(11.4, 0.0, 10.0).learned[0]  # the same against the constant action
    assert _report(11.5, 0.0, 10.0).learned[0]
    assert not _report(11.5, 10.0, 0.0, se=(1.0, 2.0, 0.0)).learned[0]  # sqrt(5) = 2.24
    assert _report(10.6, 10.0, 0.0, se=(0.3, 0.4, 0.0)).learned[0]  # hypot(0.3, 0.4) = 0.5
    assert not _report(10.4, 10.0, 0.0, se=(0.3, 0.4, 0.0)).learned[0]
    assert not _report(np.nan, 10.0, 0.0).learned[0]
    np.testing.assert_allclose(preflight.standard_error(np.array([1.0, 3.0, 5.0, 7.0])),
                               np.std([1, 3, 5, 7], ddof=1) / 2)  # fmt: skip
    with pytest.raises(ValueError, match="episodes must be >= 2"):
        preflight.check_experts(_domain(pe.action_chain()), _tabular_q([OPTIMAL]), CFG,
                                jax.random.key(0), episodes=1)  # fmt: skip


@pytest.mark.pipeline
def test_no_expert_beats_the_best_constant_action_stops_the_run():
    # A one-step instance: no policy beats the best constant action, whatever it learned.
    domain = _domain(pe.one_step_action_reward((1.0, 0.0, -1.0)))
    report = preflight.check_experts(domain, _tabular_q([FIRST]), CFG, jax.random.key(0))
    assert report.greedy[0] == pytest.approx(report.best_constant[0]) == 1.0  # ties do not count
    with pytest.raises(preflight.ExpertsDidNotLearn):
        preflight.require_learned(report, "--expert-episodes (now 4)")


@pytest.mark.pipeline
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


@pytest.mark.slow
def test_cli_stops_after_the_experts_in_one_line_with_status_5(tmp_path, capsys):
    pytest.importorskip("gymnax")
    from experiments import gymnax as gymnax_exp

    out = tmp_path / "mountaincar"
    # MountainCar's reward is -1 a step until the goal: 200 transitions (one episode) miss it,
    # so greedy, random and constant all score -200 (a CartPole net at init already beats random).
    capsys.readouterr()
    status = gymnax_exp.main(["--env", "MountainCar-v0", "--vary", "gravity=0.1", "--expert-steps",
                              "200", "--out", str(out), "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert status == 5, err[-3000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err[-3000:]
    assert "no expert learned" in lines[0] and "--expert-steps (now 200)" in lines[0]
    assert "--force" in lines[0]
    assert any(out.glob("artifacts/experts-*")) and not any(out.glob("artifacts/bnn-*"))
    assert not (out / "results.json").exists()


def _noise_domain(n: int = 4) -> Domain:
    params = pe.NoiseParams(scale=jnp.linspace(1.0, 2.0, n))
    names = tuple(f"noise_{i}" for i in range(n))
    return Domain("noise", pe.NoiseProbe(), params, names, params, names, None)


# 10 transitions per expert, under learning_starts: the networks stay as initialized
UNTRAINED = ddqn.DDQNConfig(hidden=(16,), num_steps=10, learning_starts=50, batch_size=4,
                            buffer_capacity=64)  # fmt: skip


def _untrained_report(domain: Domain, seed: int) -> preflight.ExpertPreflight:
    """The pipeline's check of ``seed``'s experts, trained on :data:`UNTRAINED`'s budget (their
    initial networks)."""
    keys = stage_keys(seed)
    q = init_networks(domain, expert_keys(keys.batch.experts), domain.train_params, UNTRAINED)
    return preflight.check_experts(domain, q, UNTRAINED, preflight_key(keys.batch))


def _beats_means(r: preflight.ExpertPreflight) -> np.ndarray:
    """The rule without a margin: the greedy mean above both references' means."""
    return (r.greedy > r.random) & (r.greedy > r.best_constant)


@pytest.mark.slow  # moved out of the default suite to keep it under 10 minutes
def test_untrained_experts_on_a_noise_family_stop_at_three_seeds(tmp_path):
    """Where no policy beats another (NoiseProbe), experts given a budget under learning_starts
    stop the run (status 5) at seeds 1, 3 and 5, though at each some expert's mean beats both
    references' means. Over seeds 0-19 the rule without a margin let 15 runs through, this one
    3: one standard error on 4 instances still lets some chance through."""
    from experiments.cli import exit_status

    domain = _noise_domain()
    config = TransferConfig(batch=BatchConfig(ddqn=UNTRAINED, bnn_max_transitions=8))
    for seed in (1, 3, 5):
        logged: list[str] = []
        status = exit_status(lambda seed=seed, logged=logged: run(
            domain, config, seed=seed, cache=StageCache(tmp_path / str(seed)),
            log=logged.append))  # fmt: skip
        assert status == 5, logged
        assert any(m.startswith("pre-flight: 0 of 4 experts") for m in logged), logged
        report = _untrained_report(domain, seed)  # the experts the run checked, again
        assert _beats_means(report).any() and not report.learned.any()
    through = [(_beats_means(r).any(), r.learned.any())
               for r in (_untrained_report(domain, s) for s in range(20))]  # fmt: skip
    old, new = (sum(x) for x in zip(*through, strict=True))
    assert old >= 12 and new <= 4, (old, new)
