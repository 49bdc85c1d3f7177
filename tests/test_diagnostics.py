"""The transfer-gap diagnostics: vmapped references against plain loops, and their scoring."""

from __future__ import annotations

import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs.core import index_tree, rollout, stack_trees
from dpt_jax.learn import ddqn, policy
from dpt_jax.transfer import diagnostics, methods
from dpt_jax.transfer.evaluate import EvalResults, MethodResults, score
from dpt_jax.transfer.families import navigation_domain
from dpt_jax.transfer.preflight import best_constant
from dpt_jax.transfer.score_types import to_json
from experiments.document import gap_entry

EPSILON = 0.15


def _fake_artifacts(env, n_train: int, latent_dim: int, ddqn_cfg: ddqn.DDQNConfig):
    """Only the fields transfer_gap reads: two distilled members, latents, expert networks."""
    key = jax.random.key(0)
    k_rows, k_lab, k_lat, k_q, *k_members = jax.random.split(key, 6)
    rows = jax.random.normal(k_rows, (256, env.obs_dim + latent_dim))
    labels = jax.random.randint(k_lab, (256,), 0, env.num_actions)
    cfg = policy.PolicyConfig(hidden=(16,), num_steps=50)
    members = [
        policy.train(k, cfg, rows, labels, jnp.ones(256, bool), env.num_actions)[0]
        for k in k_members[:2]
    ]
    trainer = ddqn.make_train(ddqn_cfg, env)
    q_keys = jax.random.split(k_q, n_train)
    experts = stack_trees([trainer.init(k, None).online_params for k in q_keys])
    return types.SimpleNamespace(
        distill=types.SimpleNamespace(policy_state=stack_trees(members)),
        bnn_state=types.SimpleNamespace(latents=jax.random.normal(k_lat, (n_train, latent_dim))),
        experts=types.SimpleNamespace(q_params=experts),
    )


def _navigation_setup():
    """Navigation with fake artifacts and a config that explores like its test phase."""
    domain = navigation_domain()
    ddqn_cfg = ddqn.DDQNConfig(hidden=(8,))
    return domain, domain.env, ddqn_cfg, _fake_artifacts(domain.env, domain.num_train, 3, ddqn_cfg)


@pytest.mark.slow
def test_transfer_gap_matches_plain_loops():
    domain, env, cfg, art = _navigation_setup()
    runs = 2
    keys = jax.random.split(jax.random.key(5), domain.num_test * runs).reshape(-1, runs)
    gap = diagnostics.transfer_gap(domain, art, EPSILON, cfg, keys)
    n = domain.num_train
    assert gap.held_returns.shape == (domain.num_test, n + 1, runs)
    assert gap.expert_returns.shape == (domain.num_test, n, runs)

    act = methods.distilled_act(env, EPSILON, art.distill.policy_state)
    trainer = ddqn.make_train(cfg, env)
    # One episode at a time (jitted once each, the latent or network an argument).
    held_one = jax.jit(
        lambda k, p, w: rollout(env, lambda kk, o: act(w, kk, o), k, p).episode_return
    )
    expert_one = jax.jit(
        lambda k, p, qp: rollout(
            env, lambda kk, o: trainer.act(qp, kk, o, jnp.asarray(0.0)), k, p
        ).episode_return
    )
    ws = np.concatenate([art.bnn_state.latents, art.bnn_state.latents.mean(0, keepdims=True)])
    for i in range(domain.num_test):
        params = domain.test_instance(i)
        for r in range(runs):
            for j, w in enumerate(ws):
                ref = float(held_one(keys[i, r], params, jnp.asarray(w)))
                got = float(gap.held_returns[i, j, r])
                assert got == pytest.approx(ref, rel=1e-6, abs=1e-4), (i, j, r)
            for j in range(n):
                ref = float(expert_one(keys[i, r], params, index_tree(art.experts.q_params, j)))
                got = float(gap.expert_returns[i, j, r])
                assert got == pytest.approx(ref, rel=1e-6, abs=1e-4), (i, j, r)
    assert not np.asarray(gap.held_faults).any() and not np.asarray(gap.expert_faults).any()
    # Different latents make different episodes (the latent input is not ignored).
    assert len(np.unique(np.asarray(gap.held_returns)[:, :, 0])) > 1

    with pytest.raises(ValueError, match="keys must have shape"):
        diagnostics.transfer_gap(domain, art, EPSILON, cfg, keys[:1])


@pytest.mark.pipeline
def test_distillation_fidelity_matches_plain_loops():
    domain, env, cfg, art = _navigation_setup()
    episodes = 3
    keys = jax.random.split(jax.random.key(7), domain.num_train * episodes).reshape(-1, episodes)
    fid = diagnostics.distillation_fidelity(domain, art, EPSILON, keys)
    assert fid.own_returns.shape == fid.mean_returns.shape == (domain.num_train, episodes)

    act = methods.distilled_act(env, EPSILON, art.distill.policy_state)
    held_one = jax.jit(
        lambda k, p, w: rollout(env, lambda kk, o: act(w, kk, o), k, p).episode_return
    )
    w_mean = jnp.mean(art.bnn_state.latents, axis=0)
    for n in range(domain.num_train):
        params = index_tree(domain.train_params, n)
        for e in range(episodes):
            own = float(held_one(keys[n, e], params, art.bnn_state.latents[n]))
            at_mean = float(held_one(keys[n, e], params, w_mean))
            assert float(fid.own_returns[n, e]) == pytest.approx(own, rel=1e-6, abs=1e-4)
            assert float(fid.mean_returns[n, e]) == pytest.approx(at_mean, rel=1e-6, abs=1e-4)
    assert not np.asarray(fid.own_faults).any() and not np.asarray(fid.mean_faults).any()
    # The own latent is the instance's, not a shared one: the two instances' latents differ.
    assert not np.allclose(fid.own_returns, fid.mean_returns)

    with pytest.raises(ValueError, match="keys must have shape"):
        diagnostics.distillation_fidelity(domain, art, EPSILON, keys[:1])


def test_gap_entry_scores_against_r_best_nulls_and_summary():
    domain = types.SimpleNamespace(train_names=("a", "b"), test_names=("x", "y", "z"))

    def returns(*per_instance):
        r = np.asarray([[v, v] for v in per_instance])
        return MethodResults(r, np.zeros_like(r), r[..., None], np.zeros(r.shape, bool), 0.0,
                             (None,) * 3)

    methods_results = {
        "random": returns(0.0, 10.0, 0.0),
        "oracle": returns(100.0, 4.0, 10.0),  # y: oracle worse than random; an expert is not
        "DPT": returns(50.0, 7.0, 5.0),
        "PCA": returns(0.0, 0.0, 0.0),
        "HiP-MDP": returns(0.0, 0.0, 0.0),
    }
    held = np.array([[[90.0, 70.0], [20.0, 20.0], [40.0, 40.0]]] * 3)  # (3, n + 1, 2 runs)
    held[2] = [[5.0, 5.0], [8.0, 8.0], [1.0, 1.0]]
    held_faults = np.zeros(held.shape, bool)
    held_faults[2, 1, 1] = True  # one faulted run: that (instance, latent) has no score
    expert = np.array([[[100.0, 100.0], [0.0, 0.0]]] * 3)
    gap = diagnostics.TransferGap(
        held_returns=held, held_faults=held_faults,
        expert_returns=expert, expert_faults=np.zeros(expert.shape, bool),
    )
    results = EvalResults(methods=methods_results, gap=gap, oracle=None, keys=None)
    sc = score(domain, results)
    assert sc.r_best == (100.0, 100.0, 100.0)  # expert "a" everywhere, not the weak oracle
    assert sc.best_policy[1] == "expert a" and sc.undefined == ()
    entry = gap_entry(domain, gap, sc)
    assert entry["held_latents"] == ["a", "b", "mean"]
    assert entry["held_scores"][0] == pytest.approx([0.8, 0.2, 0.4])
    assert entry["held_scores"][1] == pytest.approx([70 / 90, 10 / 90, 30 / 90])
    assert entry["held_scores"][2][1] is None and entry["held_faults"][2] == [False, True, False]
    assert entry["held_scores"][2][0] == pytest.approx(0.05)
    s = entry["summary"]
    assert s["DPT"] == pytest.approx((0.5 - 3 / 90 + 0.05) / 3)
    assert s["held_at_mean"] == pytest.approx((0.4 + 30 / 90 + 0.01) / 3)
    assert s["held_at_best_latent"] == pytest.approx((0.8 + 70 / 90 + 0.05) / 3)  # 0.08 faulted
    assert s["best_expert"] == pytest.approx(1.0)
    json.dumps(entry, allow_nan=False)
    json.dumps(to_json(sc), allow_nan=False)


def test_best_constant_skips_faulted_actions():
    returns = np.array([[5.0, 7.0], [np.nan, 100.0], [8.0, 8.0]])  # (actions, episodes)
    faults = np.array([[False, False], [True, False], [False, False]])
    assert best_constant(returns, faults) == (8.0, 2, [1])  # action 1's 100 is not evidence
    clean = np.array([[5.0, 7.0], [90.0, 100.0], [8.0, 8.0]])
    assert best_constant(clean, np.zeros_like(faults)) == (95.0, 1, [])
    assert best_constant(returns, np.ones_like(faults)) == (None, None, [0, 1, 2])
