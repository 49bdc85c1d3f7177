"""python -m experiments.variants: test-phase variants from a finished run's checkpoints."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from experiments import navigation as nav_exp
from experiments import runner, variants
from experiments.runner import run_experiment

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["--quick", "--runs", "2"]
# three instances where navigation's default test set is its two training classes
INSTANCES = [{"name": "b1", "theta": 1}, {"name": "a0", "theta": 0}, {"name": "c1", "theta": 1}]


def _fake_run(tmp_path: Path, seeds: tuple[int, ...], doc: dict | None = None) -> Path:
    """A directory that looks like a finished ``--seeds`` run of navigation (no checkpoints: the
    errors come first)."""
    doc = doc or {"command": {"module": "experiments.navigation", "argv": []},
                  "test_instances": [{"name": n} for n in nav_exp.SPEC.build_domain(
                      None, None).test_names]}  # fmt: skip
    for seed in seeds:
        (tmp_path / "run" / f"seed_{seed}").mkdir(parents=True)
        (tmp_path / "run" / f"seed_{seed}" / "results.json").write_text(
            json.dumps({**doc, "seed": seed}))
    return tmp_path / "run"


@pytest.mark.parametrize("argv, needle", [
    (["--variant", "DTP"], "'DTP'"),
    (["--variant", "DPT", "--variant", "DPT"], "labels must differ"),
    (["--variant", "DPT", "--only-seeds", "0,3"], "[3]"),
    (["--variant", "DPT", "--json", "nowhere/t.json"], "nowhere"),
    (["--set", "eval.infer_steps=0", "--variant", "DPT"], "eval.infer_steps=0"),
    (["--variant", "DPT", "--set", "batch.ddqn.hidden=8"], "batch.ddqn.hidden=8"),
    (["--variant", "DPT", "--", "--test-instances", "none.json"], "none.json"),
])
def test_errors_are_one_line_and_status_2(tmp_path, capsys, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    assert variants.main([str(_fake_run(tmp_path, (0, 1))), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and needle in err, err


@pytest.mark.parametrize("doc, needle", [
    ({"seed": 0, "results_format": 99}, "results format 99"),
    ({"seed": 0}, "command"),  # written before results.json named its command
    ({"seed": 0, "command": {"module": "no_such_module", "argv": []}}, "no_such_module"),
])
def test_a_run_that_cannot_be_rebuilt_is_refused(tmp_path, capsys, doc, needle):
    (tmp_path / "results.json").write_text(json.dumps(doc))
    assert variants.main([str(tmp_path), "--variant", "DPT"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and needle in err, err
    assert variants.main([str(tmp_path / "empty"), "--variant", "DPT"]) == 2


def _doc(*argv: str, test_names=None) -> dict:
    names = test_names or nav_exp.SPEC.build_domain(None, None).test_names
    return {"command": {"module": "experiments.navigation", "argv": list(argv)},
            "test_instances": [{"name": n} for n in names]}


def test_the_run_gives_the_settings_and_the_flags_after_dashes_change_them(tmp_path):
    """The run's --quick, --set and test set come from results.json; flags after -- change
    them, a new test set replacing the run's as a whole."""
    drawn = nav_exp.SPEC.build_domain(4, None, test_seed=777).test_names
    doc = _doc("--quick", "--runs", "2", "--num-test", "4", "--test-seed", "777",
               test_names=drawn)
    _, args, test_set = variants.experiment(doc, tmp_path, [])
    assert args.quick and args.config.eval.num_runs == 2 and test_set.test_names == drawn
    _, args, _ = variants.experiment(doc, tmp_path, ["--set", "eval.num_runs=3"])
    assert args.config.eval.num_runs == 3
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(INSTANCES))
    _, args, test_set = variants.experiment(doc, tmp_path, ["--test-instances", str(path)])
    assert test_set.test_names == ("b1", "a0", "c1") and args.quick
    np.testing.assert_array_equal(np.asarray(test_set.test_params.theta), [1, 0, 1])


TINY_MODULE = """
from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer.config import BatchConfig, EvalConfig, TransferConfig
from dpt_jax.transfer.families import navigation_domain
from experiments.runner import ExperimentSpec

DDQN = DDQNConfig(hidden=(8,), num_episodes=2, buffer_capacity=300, batch_size=16,
                  learning_starts=20)
CONFIG = TransferConfig(
    batch=BatchConfig(ddqn=DDQN, bnn=BNNConfig(hidden=(6,), latent_dim=2, num_samples=2,
                      num_alternations=1, posterior_steps=3, latent_steps=3, batch_size=16),
                      policy=PolicyConfig(hidden=(6,), num_steps=5, batch_size=32),
                      expert_rollout_episodes=1, dagger_steps=3, bnn_max_transitions=100),
    eval=EvalConfig(update_every=10, max_updates=2, infer_steps=2, hipmdp_model_samples=2,
                    num_runs=1, hipmdp_ddqn=DDQN),
)
SPEC = ExperimentSpec("tiny", navigation_domain, CONFIG, {})
"""


@pytest.mark.pipeline
def test_variants_of_a_users_own_experiment_take_its_settings(tmp_path, monkeypatch, capsys):
    """``variants RUN --variant DPT`` on a run of the user's own module (tiny budgets) replays
    its DPT with no other flag; changing the batch phase after -- is refused naming what
    differs from the run's settings."""
    (tmp_path / "tiny_family.py").write_text(TINY_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import tiny_family

    run_dir = tmp_path / "tiny"
    assert runner.main(tiny_family.SPEC, ["--out", str(run_dir), "--runs", "2", "--force",
                                          "--no-progress"]) == 0  # fmt: skip
    ran = json.loads((run_dir / "results.json").read_text())
    assert ran["command"]["module"] == "tiny_family"
    doc = variants.run([str(run_dir), "--variant", "DPT", "--variant", "snap=DPT",
                        "--set", "eval.infer_steps=0"])  # fmt: skip
    np.testing.assert_allclose(doc["table"]["DPT"]["returns"][0], ran["methods"]["DPT"]["returns"],
                               rtol=1e-5, atol=1e-4)  # fmt: skip
    assert np.shape(doc["table"]["snap"]["returns"]) == (1, 2, 2)
    capsys.readouterr()
    for change, needle in ((["--set", "batch.ddqn.num_episodes=3"],
                            "batch.ddqn.num_episodes=3 (the run's: 2)"),
                           (["--quick"], "these settings are --quick, the run was not")):
        assert variants.main([str(run_dir), "--variant", "DPT", "--", *change]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and needle in err, err


@pytest.fixture(scope="module")
def nav_run(tmp_path_factory) -> Path:
    """A finished quick navigation ``--seeds 0`` run."""
    run_dir = tmp_path_factory.mktemp("variants") / "nav"
    run_experiment(nav_exp.SPEC, [*QUICK, "--out", str(run_dir), "--seeds", "0",
                                  "--no-progress"])  # fmt: skip
    return run_dir


@pytest.mark.slow
def test_variants_play_the_test_instances_file(nav_run, tmp_path):
    """``-- --test-instances FILE`` plays the file's instances: DPT's episodes are those of
    ``python -m experiments.navigation --test-instances FILE`` on the same checkpoints."""
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(INSTANCES))
    doc = variants.run([str(nav_run), "--variant", "DPT", "--variant", "robust", "--",
                        "--test-instances", str(path)])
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
