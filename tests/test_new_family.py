"""Families the project does not ship: make_domain, the two examples of docs/new_family.md run end
to end in quick mode, and the spec ``python -m experiments.gymnax`` builds (its bad input:
tests/test_pipeline.py)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dpt_jax.envs.core import index_tree
from dpt_jax.transfer.families import FAMILY_PANEL_SEED, FAMILY_TEST_SEED, make_domain
from dpt_jax.transfer.methods import names
from dpt_jax.transfer.score_types import scores_of

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
HAS_GYMNAX = importlib.util.find_spec("gymnax") is not None
NO_GYMNAX = 'gymnax is an optional extra (pip install -e ".[gymnax]")'
ENV = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
# A quick run is mostly XLA compilation; the cheapest CPU backend optimization halves it (what is
# asserted here is shapes, finiteness and bounds, not the numbers themselves).
FAST_COMPILE = {**ENV, "XLA_FLAGS": "--xla_backend_optimization_level=0 "
                "--xla_llvm_disable_expensive_passes=true " + os.environ.get("XLA_FLAGS", "")}


def _load_example(name: str):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


OWN = _load_example("own_family")


# ---------------------------------------------------------------------------------------------
# The examples, end to end (both at once: each is mostly compilation on one core)

RUN_EXAMPLE = (
    "import runpy, sys\n"
    "from dpt_jax.artifacts import atomic_write_json\n"
    "from experiments.document import results_document\n"
    "out = runpy.run_path(sys.argv[1], run_name='example')['main'](True)\n"
    "atomic_write_json(sys.argv[2], results_document(out))\n"
)


def _check_doc(doc: dict, num_test: int, runs: int) -> None:
    assert {"env", "methods", "scores", "transfer_gap", "experts", "test_instances"} <= set(doc)
    assert set(doc["methods"]) == set(names()) and len(doc["test_instances"]) == num_test
    for m in names():
        returns = np.asarray(doc["methods"][m]["returns"], dtype=float)
        assert returns.shape == (num_test, runs) and np.all(np.isfinite(returns)), m
        assert not any(doc["methods"][m]["faults"]), m
    scores = scores_of(doc)
    assert {"DPT", "HiP-MDP", "PCA", "oracle"} <= set(scores.methods)
    dpt = scores.methods["DPT"]
    assert dpt.mean is not None and np.isfinite(dpt.mean)
    assert dpt.lo <= dpt.mean <= dpt.hi
    assert set(scores.paired) == {"DPT - HiP-MDP", "DPT - PCA", "DPT - robust"}


# About two minutes of compiling: outside the default suite, which must stay under 10 minutes;
# run with `python -m pytest -m slow tests/test_new_family.py`.
@pytest.mark.slow
def test_both_examples_run_end_to_end_in_quick_mode(tmp_path):
    names = ["own_family"] + (["gymnax_family"] if HAS_GYMNAX else [])
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", RUN_EXAMPLE, str(EXAMPLES / f"{name}.py"),
             str(tmp_path / f"{name}.json")],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=FAST_COMPILE,
            cwd=tmp_path,
        )
        for name in names
    }
    outputs = {name: p.communicate(timeout=600) for name, p in procs.items()}
    for name, p in procs.items():
        assert p.returncode == 0, (name, outputs[name][1][-3000:])
        stdout = outputs[name][0]
        assert re.search(r"^DPT +score -?\d\.\d{3} \[", stdout, re.M), stdout
        assert re.search(r"^DPT - PCA +score ", stdout, re.M), stdout
    own = json.loads((tmp_path / "own_family.json").read_text())
    _check_doc(own, num_test=2, runs=1)
    assert own["domain"] == "pointmass" and own["env"] == {"name": "pointmass", "dt": 0.1,
                                                            "goal": 1.0}
    assert own["train_instances"] == [f"train_{i}" for i in range(8)]
    if not HAS_GYMNAX:
        pytest.skip(f"gymnax example not run: {NO_GYMNAX}")
    gym = json.loads((tmp_path / "gymnax_family.json").read_text())
    _check_doc(gym, num_test=2, runs=1)
    assert gym["domain"] == "gymnax-CartPole-v1"
    assert gym["env"]["vary"] == {"length": 0.3, "masspole": 0.3}
    assert gym["train_instances"] == [f"CartPole-v1_{i:03d}" for i in range(8)]


@pytest.mark.slow
@pytest.mark.skipif(not HAS_GYMNAX, reason=NO_GYMNAX)
def test_library_path_and_cli_give_the_same_numbers_for_one_seed(tmp_path):
    """examples/gymnax_family.py (``run`` in a user program) and ``python -m experiments.gymnax``
    on the same family, instances, budgets and seed: every method's returns to the bit."""
    lib = subprocess.Popen(
        [sys.executable, "-c", RUN_EXAMPLE, str(EXAMPLES / "gymnax_family.py"),
         str(tmp_path / "lib.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=FAST_COMPILE, cwd=tmp_path,
    )
    cli = subprocess.Popen(
        [sys.executable, "-m", "experiments.gymnax", "--env", "CartPole-v1", "--vary",
         "length=0.3,masspole=0.3", "--quick", "--num-test", "2", "--runs", "1", "--panel", "0",
         "--out", str(tmp_path / "cli"), "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=FAST_COMPILE, cwd=ROOT,
    )
    for p in (lib, cli):
        _, err = p.communicate(timeout=900)
        assert p.returncode == 0, err[-3000:]
    a = json.loads((tmp_path / "lib.json").read_text())
    b = json.loads((tmp_path / "cli" / "results.json").read_text())
    assert a["config"] == b["config"] and a["train_instances"] == b["train_instances"]
    # the same instances (the example names them test_i, the CLI new_<env>_i)
    assert [t["params"] for t in a["test_instances"]] == [t["params"] for t in b["test_instances"]]
    for m in names():
        assert a["methods"][m]["returns"] == b["methods"][m]["returns"], m


def test_the_doc_shows_each_example_as_it_is():
    doc = (ROOT / "docs" / "new_family.md").read_text()
    for name in ("own_family", "gymnax_family"):
        path = EXAMPLES / f"{name}.py"
        assert path.read_text().rstrip("\n") in doc, f"docs/new_family.md lacks {name}.py as it is"


# ---------------------------------------------------------------------------------------------
# make_domain


def test_make_domain_counts_are_presets_and_seeded_prior_draws():
    env = OWN.PointMass()
    domain = make_domain(env, 5, 3)
    assert domain.name == "pointmass"
    assert domain.train_names == tuple(f"train_{i}" for i in range(5))
    assert domain.test_names == ("test_0", "test_1", "test_2")
    np.testing.assert_array_equal(domain.train_params.mass, env.presets().mass[:5])
    drawn = env.sample_params(jax.random.key(FAMILY_TEST_SEED), 3)
    np.testing.assert_array_equal(domain.test_params.friction, drawn.friction)
    assert domain.model_reward == env.model_reward and not domain.normalize_rewards
    other = make_domain(env, env.presets(), drawn, name="pm", test_names=["a", "b", "c"],
                        model_reward=lambda o, a, n: (jnp.float32(0.0), jnp.asarray(False)))
    assert other.name == "pm" and other.num_train == 8 and other.test_names == ("a", "b", "c")


# ---------------------------------------------------------------------------------------------
# python -m experiments.gymnax


@pytest.mark.skipif(not HAS_GYMNAX, reason=NO_GYMNAX)
def test_cli_spec_instances_and_panel():
    from experiments import gymnax as gymnax_exp

    spec = gymnax_exp.spec_from_argv(["--env", "CartPole-v1", "--vary", "length=0.3,masspole=0.3"])
    domain = spec.build_domain(None, None)
    assert domain.name == "gymnax-CartPole-v1" and domain.num_train == 8 and domain.num_test == 3
    assert domain.train_names[0] == "CartPole-v1_000"
    panel = spec.build_domain(spec.panel_size, None, test_seed=spec.panel_seed)
    assert (spec.panel_size, spec.quick_panel_size, spec.panel_seed) == (10, 2, FAMILY_PANEL_SEED)
    assert panel.num_test == 10 and panel.train_names == domain.train_names
    assert float(index_tree(panel.test_params, 0).length) != float(domain.test_params.length[0])
    given = spec.build_domain(None, [{"name": "long", "perturbation": {"length": 0.5}}])
    assert given.test_names == ("long",)
    np.testing.assert_allclose(given.test_params.length, [0.75], rtol=1e-6)
    np.testing.assert_allclose(given.test_params.polemass_length, [0.075], rtol=1e-6)
    assert spec.config.batch.ddqn.num_steps == 500_000  # a budget in transitions
    quick = spec.config.quick()
    assert quick.batch.ddqn.num_steps == 2_000 and quick.oracle.steps == 2_000  # QUICK_CAPS
    assert spec.config.eval.hipmdp_ddqn.num_steps == 0
    flipped = gymnax_exp.spec_from_argv(["--env", "CartPole-v1", "--vary",
                                         "force_mag=0.3,length=0.3", "--flip", "force_mag"])
    assert flipped.name == "gymnax-CartPole-v1-flip-force_mag" and "signs hidden" in flipped.paper[
        "unit_note"]  # fmt: skip
    flipped_domain = flipped.build_domain(None, None)
    np.testing.assert_array_equal(np.sign(flipped_domain.train_params.force_mag), [1, -1] * 4)


