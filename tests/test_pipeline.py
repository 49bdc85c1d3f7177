"""The runner's CLI errors, test-instance validation, the configs' ranges, and DPT's latent
inference on a family whose right w_b is known. The pipelines end to end, as programs:
tests/test_programs.py."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.artifacts import config_document
from dpt_jax.envs.core import batch_rollout, stack_trees
from dpt_jax.learn import bnn, bnn_inference, pca, policy
from dpt_jax.transfer import batch as training
from dpt_jax.transfer import batch_data, methods
from dpt_jax.transfer.config import EvalConfig, TransferConfig
from dpt_jax.transfer.episode import SeenTransitions
from dpt_jax.transfer.families import navigation_domain
from experiments import hiv as hiv_exp
from experiments import navigation as nav_exp
from experiments import runner
from experiments.instances import parse_instances


def _mains() -> dict:
    """Each CLI's ``main(argv)``, as ``python -m`` calls it (tests/test_programs.py runs them)."""
    from experiments import acrobot as acro_exp
    from experiments.scaling import driver

    mains = {m.__name__.split(".")[-1]: lambda a, m=m: runner.main(m.SPEC, a)
             for m in (nav_exp, hiv_exp, acro_exp)}
    mains["scaling"] = driver.main
    if importlib.util.find_spec("gymnax") is not None:
        from experiments import gymnax as gymnax_exp

        mains["gymnax"] = gymnax_exp.main
    return mains


CARTPOLE = ["--env", "CartPole-v1", "--vary", "length=0.3"]


@pytest.mark.parametrize(
    "module,args,needle",
    [
        ("navigation", ["--runs", "0"], "eval.num_runs must be"),
        ("navigation", ["--bogus"], "unrecognized arguments: --bogus"),
        ("navigation", ["--seed", "x"], "invalid int value"),
        ("navigation", ["--num-test", "2", "--test-instances", "f.json"], "not allowed with"),
        ("navigation", ["--test-seed", "3"], "--test-seed needs --num-test"),
        ("navigation", ["--panel", "3"], "no prior to draw a panel from"),
        ("navigation", ["--seeds", "1,1"], "distinct integers >= 0"),
        ("navigation", ["--set", "eval.bogus=1"], "eval.bogus"),
        ("navigation", ["--set", "evalx"], "PATH=VALUE"),
        ("navigation", ["--out", "{tmp}/file"], "not a directory"),
        ("navigation", ["--out", "{tmp}/other"], "another configuration"),
        ("navigation", ["--num-train", "3"], "unrecognized arguments"),
        ("hiv", ["--test-instances", "{tmp}/bad.json"], "zz"),
        ("hiv", ["--test-instances", "{tmp}/x.json"], "does not exist"),
        ("hiv", ["--num-train", "0"], "--num-train: must be >= 1"),
        ("acrobot", ["--num-train", "9", "--presets-only"], "exceeds the 8 Acrobot"),
        ("scaling", ["--num-train", "3,,4"], "an empty element"),
        ("scaling", ["--num-train", "10,10"], "distinct integers >= 1"),
        ("scaling", ["--num-train", "3,4", "--batch-only", "--available-only"], "exclude each"),
        ("scaling", ["--num-train", "10,20", "--oracle-num-train", "30"], "must be one of"),
        ("gymnax", [], "--env and --vary are required"),
        ("gymnax", ["--env", "CartPole-v0", "--vary", "length=0.3"], "unknown gymnax env"),
        ("gymnax", ["--env", "CartPole-v1", "--vary", "mass=0.3"], "'mass'"),
        ("gymnax", ["--env", "CartPole-v1", "--vary", "length=0"], "> 0"),
        ("gymnax", ["--env", "Pendulum-v1", "--vary", "m=0.1"], "discrete actions"),
        ("gymnax", [*CARTPOLE, "--flip", "masspole"], "among the varied ones"),
        ("gymnax", [*CARTPOLE, "--test-instances", "{tmp}/bad.json"], "bad.json"),
    ],
)
def test_bad_cli_input_is_one_line_and_status_2_before_any_training(
    module, args, needle, tmp_path, capsys
):
    mains = _mains()
    if module not in mains:
        pytest.skip('gymnax is an optional extra (pip install -e ".[gymnax]")')
    (tmp_path / "file").write_text("x")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "results.json").write_text(json.dumps({"report_key": "another"}))
    (tmp_path / "bad.json").write_text(
        json.dumps([{"name": "p", "perturbation": {"k2": 0.1, "zz": 0.3}}]))
    argv = [a.replace("{tmp}", str(tmp_path)) for a in args]
    if "--out" not in argv:
        argv += ["--out", str(tmp_path / "out")]
    capsys.readouterr()
    status = mains[module](argv)
    lines = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and needle in lines[0], lines
    assert not (tmp_path / "out" / "artifacts").exists()  # nothing trained
    kept = json.loads((tmp_path / "other" / "results.json").read_text())
    assert kept == {"report_key": "another"}  # another run's report is untouched


def _same_tree(a, b) -> bool:
    pairs = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    return all(np.array_equal(x, y) for x, y in pairs)


def test_test_seed_draws_other_instances_and_is_reproducible():
    from dpt_jax.transfer.families import acrobot_domain, hiv_domain

    for build in (hiv_domain, acrobot_domain, navigation_domain):
        default = build(6).test_params
        same = build(6, test_seed=None).test_params
        other = build(6, test_seed=777).test_params
        again = build(6, test_seed=777).test_params
        assert _same_tree(default, same) and _same_tree(other, again)
        assert not _same_tree(default, other)


def test_parse_instances_validation():
    ok = parse_instances([{"name": "a", "perturbation": {"k1": 0.1}}], "hiv")
    assert ok == [{"name": "a", "perturbation": {"k1": 0.1}}]
    assert parse_instances([{"name": "n", "theta": 1}], "navigation")[0]["theta"] == 1
    bad_docs = [
        ({"name": "a"}, "hiv", "non-empty JSON list"),
        ([], "hiv", "non-empty JSON list"),
        ([{"name": "a", "perturbation": {"k1": -1.0}}], "hiv", "k1"),
        ([{"name": "a", "perturbation": {"k1": "big"}}], "hiv", "k1"),
        ([{"name": "a", "perturbation": {"link_mass_3": 0.1}}], "acrobot", "link_mass_3"),
        ([{"name": "a", "theta": 2}], "navigation", "theta"),
        ([{"name": "a"}], "navigation", "missing field 'theta'"),
        ([{"name": "a", "theta": 0}, {"name": "a", "theta": 1}], "navigation", "unique"),
        ([{"name": "a", "perturbation": {}, "extra": 1}], "hiv", "extra"),
        # a family of one's own without its perturb: not read as Acrobot's fields
        ([{"name": "a", "perturbation": {"gain": 0.1}}], "pointmass", "'pointmass' family"),
    ]
    for doc, kind, needle in bad_docs:
        with pytest.raises(ValueError, match=needle):
            parse_instances(doc, kind)


@pytest.mark.slow  # moved out of the default suite to keep it under 10 minutes
def test_dpt_latent_inference_finds_the_right_class():
    """On navigation, w_b inferred from a new episode lands nearer its own class's w_n."""
    domain = navigation_domain()
    env = domain.env
    key = jax.random.key(0)
    episodes = 20

    def random_policy(k, obs):
        return jax.random.randint(k, (), 0, env.num_actions)

    params = jax.tree_util.tree_map(lambda x: jnp.repeat(x, episodes, axis=0), domain.train_params)
    traj = batch_rollout(env, random_policy, jax.random.split(key, 2 * episodes), params)
    traj = jax.tree_util.tree_map(lambda x: x.reshape((2, episodes) + x.shape[1:]), traj)
    _, data = batch_data.summarize(jax.random.key(1), traj, 3000, env.num_actions)
    cfg = bnn.BNNConfig(
        hidden=(32, 32),
        latent_dim=2,
        num_samples=10,
        learning_rate=3e-3,
        batch_size=64,
        latent_learning_rate=1e-2,
        posterior_steps=200,
        latent_steps=100,
        num_alternations=6,
    )
    state = training.fit_model(jax.random.key(2), cfg, data, env.num_actions, 2)
    w = np.asarray(state.latents)
    assert np.linalg.norm(w[0] - w[1]) > 1e-2

    for cls in (0, 1):
        test = jax.tree_util.tree_map(lambda x, c=cls: x[c], domain.train_params)
        roll = batch_rollout(
            env,
            random_policy,
            jax.random.split(jax.random.key(10 + cls), 1),
            jax.tree_util.tree_map(lambda x: x[None], test),
        )
        wb = bnn_inference.infer_latent(
            jax.random.key(3),
            cfg,
            state,
            roll.obs[0],
            roll.action[0],
            roll.next_obs[0],
            roll.valid[0],
            bnn.latent_mean(state),
            200,
        )
        dists = np.linalg.norm(w - np.asarray(wb)[None], axis=1)
        assert dists[cls] < dists[1 - cls], (cls, dists)
        # Multi-start from the training latents: lands at least as near its own class.
        wb_ms = bnn_inference.infer_latent(
            jax.random.key(3), cfg, state, roll.obs[0], roll.action[0], roll.next_obs[0],
            roll.valid[0], bnn.latent_mean(state), 200, candidates=state.latents,
        )
        dists_ms = np.linalg.norm(w - np.asarray(wb_ms)[None], axis=1)
        assert dists_ms[cls] < dists_ms[1 - cls], (cls, dists_ms)
        # The test-phase re-fit honours TransferConfig.infer_multistart.
        seen = SeenTransitions(
            obs=roll.obs[0], action=roll.action[0], next_obs=roll.next_obs[0], valid=roll.valid[0]
        )
        for flag, ref in ((True, wb_ms), (False, wb)):
            got = methods.refit_latent(
                jax.random.key(3), EvalConfig(infer_steps=200, infer_multistart=flag), cfg,
                state, seen, bnn.latent_mean(state),
            )
            np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-5, atol=1e-6)
        # No gradient steps: w_b snaps to a training latent, its own class's (not the mean).
        snap = methods.refit_latent(
            jax.random.key(3), EvalConfig(infer_steps=0), cfg, state, seen,
            bnn.latent_mean(state),
        )
        np.testing.assert_array_equal(np.asarray(snap), w[cls])


@pytest.mark.slow  # moved out of the default suite to keep it under 10 minutes
def test_pca_keeps_its_own_schedule():
    """``eval.pca_update_every`` / ``pca_max_updates`` give PCA the blocks of a shared schedule
    with those values, whatever DPT's schedule is; unset, PCA follows the shared one."""
    domain = navigation_domain()
    env = domain.env
    params = jax.tree_util.tree_map(lambda x: x[0], domain.train_params)
    k_psi, k_in, k_pol, k_run = jax.random.split(jax.random.key(0), 4)
    psi = jax.random.normal(k_psi, (4, env.num_actions * env.obs_dim))
    emb = pca.fit_pca(psi, 2)
    # latents standardized by a small std: pi's action turns with w_PCA, so the schedule shows
    scale = jnp.array([1.0] * env.obs_dim + [1e-2] * 2)
    inputs = jax.random.normal(k_in, (64, env.obs_dim + 2)) * scale
    members = stack_trees([
        policy.init(k, policy.PolicyConfig(), inputs, env.num_actions, latent_dim=2)
        for k in jax.random.split(k_pol, 2)
    ])
    stage = training.PCAStage(emb, pca.project(emb, psi), members, jnp.zeros(2))
    art = SimpleNamespace(pca=stage)

    def actions(cfg: EvalConfig) -> np.ndarray:
        return np.asarray(methods.pca_method(env, cfg)(art, k_run, params).action)

    # exploration makes the transitions, hence psi_b and w_PCA, change along the episode
    shared = EvalConfig(update_every=1, max_updates=20, epsilon=0.5)
    own = dataclasses.replace(shared, pca_update_every=5, pca_max_updates=4)
    assert own.pca_schedule() == (5, 4) and shared.pca_schedule() == (1, 20)
    as_shared = dataclasses.replace(shared, update_every=5, max_updates=4)
    np.testing.assert_array_equal(actions(own), actions(as_shared))
    assert not np.array_equal(actions(own), actions(shared))
    with pytest.raises(ValueError, match=r"eval.pca_update_every must be an integer in \[1"):
        EvalConfig(pca_update_every=0)
    with pytest.raises(ValueError, match=r"eval.pca_max_updates must be an integer in \[0"):
        EvalConfig(pca_max_updates=-1)
    # part of the config's identity whether set or not
    assert config_document(EvalConfig())["pca_update_every"] is None
    assert config_document(own)["pca_update_every"] == 5


def test_transfer_config_validation():
    with pytest.raises(ValueError, match="eval.update_every"):
        EvalConfig(update_every=0)
    with pytest.raises(ValueError, match=r"eval.epsilon.*\[0.0, 1.0\]"):
        EvalConfig(epsilon=1.5)
    with pytest.raises(ValueError, match="eval.infer_num_samples"):
        TransferConfig().replace(**{"eval.infer_num_samples": 0})
    with pytest.raises(ValueError, match="unknown config field .evals.num_runs."):
        TransferConfig().replace(**{"evals.num_runs": 3})
    with pytest.raises(ValueError, match="eval must be a EvalConfig"):
        TransferConfig(eval=3)
    with pytest.raises(ValueError, match="eval.infer_steps = 0 needs eval.infer_multistart"):
        EvalConfig(infer_steps=0, infer_multistart=False)
    with pytest.raises(ValueError, match=r"eval.infer_steps must be an integer in \[0"):
        EvalConfig(infer_steps=-1)
    cfg = TransferConfig().replace(**{"eval.num_runs": 3})
    assert dataclasses.asdict(cfg)["eval"]["num_runs"] == 3


def test_quick_writes_apart_from_the_full_run():
    from experiments.runner import parse_args

    assert parse_args(nav_exp.SPEC, [])[0].out == Path("runs/navigation")
    assert parse_args(nav_exp.SPEC, ["--quick"])[0].out == Path("runs/navigation-quick")
    assert parse_args(nav_exp.SPEC, ["--quick", "--out", "x"])[0].out == Path("x")
