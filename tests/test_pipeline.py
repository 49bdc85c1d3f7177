"""Algorithm 1 end to end: quick pipelines, resume after a crash, corrupted checkpoints, CLI errors,
test-instance validation, and DPT's latent inference on a family whose right w_b is known."""

from __future__ import annotations

import dataclasses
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
from dpt_jax.transfer.methods import names
from dpt_jax.transfer.score_types import scores_of
from experiments import acrobot as acrobot_exp
from experiments import aggregate, runner
from experiments import hiv as hiv_exp
from experiments import navigation as nav_exp
from experiments.instances import parse_instances
from experiments.runner import run_experiment


def _check_results(doc: dict, domain: str, num_test: int, runs: int) -> None:
    assert doc["domain"] == domain
    assert set(doc["methods"]) == set(names())
    for key in ("python", "jax", "flax", "optax", "gymnasium", "numpy", "chex"):
        assert key in doc["versions"]
    assert len(doc["test_instances"]) == num_test
    for m in names():
        e = doc["methods"][m]
        assert np.asarray(e["returns"]).shape == (num_test, runs), m
        assert np.asarray(e["compute_s"]).shape == (num_test, runs), m
        assert np.all(np.isfinite(e["returns"])), m
        assert np.all(np.asarray(e["compute_s"]) >= 0), m
        assert len(e["curves"]) == num_test
        assert e["compile_s"] >= 0
        # The last point of the mean cumulative curve is the mean return.
        np.testing.assert_allclose(
            np.asarray(e["curves"])[:, -1], np.mean(e["returns"], axis=1), rtol=1e-5, atol=1e-3
        )
    assert len(doc["experts"]) == len(doc["train_instances"])
    for e in doc["experts"]:
        assert {"name", "greedy_return", "distilled_return"} <= set(e)
        assert "best_constant_return" not in e  # written once, in preflight
    for row in doc["preflight"]["instances"]:
        assert np.isfinite(row["best_constant_return"]) and row["constant_faulted_actions"] == []
        for field in ("distilled_return", "distilled_at_mean_return"):
            assert e[field] is None or np.isfinite(e[field]), (e["name"], field)
    gap = doc["transfer_gap"]
    n_train = len(doc["train_instances"])
    assert gap["held_latents"] == [*doc["train_instances"], "mean"]
    assert np.asarray(gap["held_returns"]).shape == (num_test, n_train + 1)
    assert np.asarray(gap["expert_returns"]).shape == (num_test, n_train)
    assert np.all(np.isfinite(gap["held_returns"])) and np.all(np.isfinite(gap["expert_returns"]))
    assert doc["results_format"] == 2
    sc = scores_of(doc)
    assert gap["summary"]["DPT"] == sc.methods["DPT"].mean
    # R_best is the best candidate's mean: the instance's best-scoring policy scores exactly 1.
    for i, best in enumerate(sc.best_policy):
        if best in sc.methods:
            assert sc.methods[best].per_instance[i] == pytest.approx(1.0), i
    for m, e in sc.methods.items():
        assert e.mean is None or e.lo <= e.mean <= e.hi, m
    assert set(sc.paired) == {"DPT - HiP-MDP", "DPT - PCA", "DPT - robust"}
    assert set(sc.oracle_ratio) == {"DPT", "HiP-MDP", "PCA", "robust"}


def _stage_files(out: Path) -> set[str]:
    return {p.name for p in (out / "artifacts").glob("*.json")}


@pytest.mark.pipeline
def test_navigation_quick_end_to_end_and_resume(tmp_path, monkeypatch, capsys):
    out = tmp_path / "seed_0"
    argv = ["--quick", "--out", str(out), "--runs", "1", "--no-progress"]
    # Crash in the BNN stage: the experts stage must already be checkpointed.
    real_fit = training.fit_model

    def crash(*args, **kwargs):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(training, "fit_model", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_experiment(nav_exp.SPEC, argv)
    assert any(name.startswith("experts-") for name in _stage_files(out))
    assert not any(name.startswith("bnn-") for name in _stage_files(out))
    monkeypatch.setattr(training, "fit_model", real_fit)
    capsys.readouterr()

    doc = run_experiment(nav_exp.SPEC, argv)
    log = capsys.readouterr().out
    assert "experts: reused checkpoint" in log
    _check_results(doc, "navigation", 2, 1)
    for name in ("results.json", "table.md", "figure2_cumulative_reward.png", "figure1_paths.png"):
        assert (out / name).stat().st_size > 0
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["methods"]["DPT"]["returns"] == doc["methods"]["DPT"]["returns"]

    # Same seed, same returns (all stages reloaded); a corrupted checkpoint is retrained.
    bnn_meta = next((out / "artifacts").glob("bnn-*.msgpack"))
    raw = bytearray(bnn_meta.read_bytes())
    raw[-1] ^= 0xFF
    bnn_meta.write_bytes(bytes(raw))
    again = run_experiment(nav_exp.SPEC, argv)
    log = capsys.readouterr().out
    assert "bnn: checkpoint" in log and "not used" in log
    assert again["methods"]["DPT"]["returns"] == doc["methods"]["DPT"]["returns"]
    assert again["methods"]["oracle"]["returns"] == doc["methods"]["oracle"]["returns"]
    # The checks and the test phase are stages too: the re-run replays none of them, and its
    # results.json is the first one's but for the wall seconds of the whole run.
    for stage in ("preflight", "oracle", "test", "checks"):
        assert f"{stage}: reused checkpoint" in log, stage
    timing = {"batch_phase_s", "total_s"}
    assert {k: v for k, v in again.items() if k not in timing} == {
        k: v for k, v in doc.items() if k not in timing
    }

    # --artifacts: another --out tests its own instances on this run's batch phase, read-only.
    source = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps([{"name": "mine_0", "theta": 0}, {"name": "mine_1", "theta": 1}]))
    other_out = tmp_path / "mine"
    reuse = ["--quick", "--runs", "1", "--no-progress", "--artifacts", str(out)]
    mine_doc = run_experiment(nav_exp.SPEC, [*reuse, "--out", str(other_out),
                                             "--test-instances", str(mine)])  # fmt: skip
    log = capsys.readouterr().out
    for stage in ("experts", "robust", "preflight", "checks"):  # the checks of its batch too
        assert f"{stage}: reused checkpoint" in log, stage
    assert [t["name"] for t in mine_doc["test_instances"]] == ["mine_0", "mine_1"]
    # the two classes again, under other names: the same numbers
    assert mine_doc["methods"]["DPT"]["returns"] == doc["methods"]["DPT"]["returns"]
    kept = {p.name.split("-")[0] for p in (other_out / "artifacts").glob("*.json")}
    assert kept == {"oracle", "test"}  # the batch phase and its checks stay in out
    # a stage the source lacks (another seed; another PCA) is one line naming it, status 2
    for extra, stage in ((["--seed", "1"], "experts"),
                         (["--set", "batch.pca_components=1"], "pca")):  # fmt: skip
        status = runner.main(nav_exp.SPEC, [*reuse, "--out", str(tmp_path / "x"), *extra])
        err = capsys.readouterr().err.strip()
        assert status == 2 and "\n" not in err, err
        assert err.startswith("error: --artifacts:") and f"stage {stage!r}" in err, err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == source


@pytest.mark.slow  # two more quick pipelines; the default suite runs one above
def test_seeds_in_one_command_reuse_a_finished_seed_and_aggregate(tmp_path, capsys):
    argv = ["--quick", "--out", str(tmp_path / "seed_0"), "--runs", "1", "--no-progress"]
    doc = run_experiment(nav_exp.SPEC, argv)
    capsys.readouterr()
    # Seeds in one command: seed 0 is this run (reused from its checkpoints), seed 1 is new.
    agg = run_experiment(nav_exp.SPEC, [*argv[:2], str(tmp_path), *argv[3:], "--seeds", "0,1"])
    log = capsys.readouterr().out
    assert "experts: reused checkpoint" in log.split("seed 1 (2 of 2)")[0]
    other = json.loads((tmp_path / "seed_1" / "results.json").read_text())
    assert other["seed"] == 1
    assert other["methods"]["random"]["returns"] != doc["methods"]["random"]["returns"]
    assert other["experts"] != doc["experts"]
    assert agg["seeds"] == [0, 1] and (tmp_path / "aggregate.md").exists()
    part = aggregate.read(tmp_path / "aggregate.json").parts["default"].scores
    per_seed = [scores_of(doc).methods["DPT"].mean, scores_of(other).methods["DPT"].mean]
    dpt = part.methods["DPT"]
    assert dpt.per_seed == tuple(per_seed)
    assert dpt.mean == pytest.approx(np.mean(per_seed)) and dpt.lo <= dpt.mean <= dpt.hi
    assert part.ci.over == "seeds, runs (instances fixed)"  # navigation's two fixed classes
    assert set(part.paired) == {"DPT - HiP-MDP", "DPT - PCA", "DPT - robust"}


@pytest.mark.parametrize(
    "spec,domain",
    [
        # Five minutes of compiling between them; the navigation run above covers the same
        # pipeline by default, these add the panel and the domains' own code paths.
        pytest.param(hiv_exp.SPEC, "hiv", marks=pytest.mark.slow),
        pytest.param(acrobot_exp.SPEC, "acrobot", marks=pytest.mark.slow),
    ],
)
def test_quick_end_to_end(tmp_path, spec, domain):
    out = tmp_path / domain
    doc = run_experiment(
        spec,
        ["--quick", "--out", str(out), "--runs", "1", "--num-test", "1", "--panel", "2",
         "--no-progress"],
    )
    _check_results(doc, domain, 1, 1)
    table = (out / "table.md").read_text()
    assert table.count("|") > 20 and "## Panel: 2 instances from the prior" in table
    panel = doc["panel"]
    assert len(panel["test_instances"]) == 2 and panel["role"] == "reported"
    for m in names():
        assert np.asarray(panel["methods"][m]["returns"]).shape == (2, 1), m
    panel_scores = scores_of(panel)
    assert set(panel_scores.paired) == {"DPT - HiP-MDP", "DPT - PCA", "DPT - robust"}
    assert panel["transfer_gap"]["summary"]["DPT"] == panel_scores.methods["DPT"].mean
    # The panel's instances are the domain's fixed panel draw, not the --num-test ones.
    assert panel["test_instances"][0]["params"] != doc["test_instances"][0]["params"]


def _main(capsys, spec: runner.ExperimentSpec, *args: str) -> tuple[int, list[str]]:
    """A runner's CLI in process (``main(spec, argv)``, as ``python -m`` calls it): its exit
    status and the lines it wrote to stderr. tests/test_packaging.py runs the programs."""
    capsys.readouterr()
    status = runner.main(spec, list(args))
    return status, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--runs", "0"], "--runs 0: eval.num_runs must be"),
        (["--bogus"], "unrecognized arguments: --bogus"),
        (["--seed", "x"], "invalid int value"),
        (["--num-test", "2", "--test-instances", "f.json"], "not allowed with"),
        (["--test-seed", "3"], "--test-seed needs --num-test"),
        (["--num-test", "2", "--test-seed", "-1"], "argument --test-seed: must be >= 0"),
        (["--panel", "-1"], "argument --panel: must be >= 0"),
        (["--panel", "3"], "no prior to draw a panel from"),
        (["--seeds", "1,1"], "distinct integers >= 0"),
        (["--seeds", "0,x"], "'x' is not an integer"),
        (["--set", "eval.bogus=1"], "unknown config field 'eval.bogus'"),
        (["--set", "eval.infer_steps=-1"], "eval.infer_steps must be an integer in [0"),
        (["--set", "evalx"], "expected PATH=VALUE"),
        (["--set", "model.x=1"], "the configuration has the fields batch, eval, oracle"),
    ],
)
def test_cli_bad_flags_one_line(args, needle, capsys):
    status, lines = _main(capsys, nav_exp.SPEC, *args)
    assert status == 2
    assert len(lines) == 1 and needle in lines[0], lines


@pytest.mark.pipeline
def test_cli_bad_instance_file_fails_before_training(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{"name": "p", "perturbation": {"k2": 0.1, "zz": 0.3}}]))
    status, lines = _main(capsys, hiv_exp.SPEC, "--test-instances", str(bad), "--out",
                          str(tmp_path / "o"))  # fmt: skip
    assert status == 2
    assert len(lines) == 1 and "zz" in lines[0] and "bad.json" in lines[0], lines
    assert not (tmp_path / "o").exists()
    status, lines = _main(capsys, hiv_exp.SPEC, "--test-instances", str(tmp_path / "x.json"))
    assert status == 2 and "does not exist" in lines[0]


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


@pytest.mark.pipeline
def test_cli_out_problems_are_one_line_and_status_2(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    other = tmp_path / "other"
    other.mkdir()
    (other / "results.json").write_text(json.dumps({"report_key": "another configuration"}))
    cases = [
        (["--out", str(a_file)], "exists and is not a directory"),
        (["--out", "/proc/x/y"], "cannot create /proc/x/y"),
        (["--out", str(other)], "holds the report of another configuration"),
    ]
    for args, needle in cases:
        status, lines = _main(capsys, nav_exp.SPEC, "--quick", *args)
        assert status == 2 and len(lines) == 1 and needle in lines[0], (args, lines)
    assert json.loads((other / "results.json").read_text()) == {
        "report_key": "another configuration"
    }  # the old report is untouched


def test_quick_writes_apart_from_the_full_run():
    from experiments.runner import parse_args

    assert parse_args(nav_exp.SPEC, [])[0].out == Path("runs/navigation")
    assert parse_args(nav_exp.SPEC, ["--quick"])[0].out == Path("runs/navigation-quick")
    assert parse_args(nav_exp.SPEC, ["--quick", "--out", "x"])[0].out == Path("x")
