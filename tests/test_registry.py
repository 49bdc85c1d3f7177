"""A test-phase method added as docs/architecture.md says ("A new test-phase method"): one builder
and one registry entry, registered at runtime, is played, scored, paired with DPT and reported in
the table, the panel, the console and the curves, with nothing else edited."""

from __future__ import annotations

import dataclasses

import pytest

from dpt_jax.learn import bnn
from dpt_jax.transfer import methods
from dpt_jax.transfer.episode import adaptive_episode
from dpt_jax.transfer.score_types import scores_of
from experiments import figures, report
from experiments import navigation as nav_exp
from experiments.runner import run_experiment
from tests.test_benchmarks import TINY

NAME = "held-mean"


def held_mean(env, cfg):
    """pi(s, w) held at the mean training latent for the whole episode (never re-fitted)."""

    def episode(art, key, params):
        act = methods.distilled_act(env, cfg.epsilon, art.distill.policy_state)
        keep = lambda w, k, seen: w  # noqa: E731
        result, _ = adaptive_episode(env, key, params, bnn.latent_mean(art.bnn_state), act, keep,
                                     cfg.update_every, cfg.max_updates)  # fmt: skip
        return result

    return episode


@pytest.mark.pipeline
def test_a_method_registered_at_runtime_is_scored_and_reported(tmp_path, monkeypatch):
    monkeypatch.setitem(methods.REGISTRY, NAME, methods.Method(
        lambda env, cfg, bnn_cfg, ddqn_cfg, model_reward: held_mean(env, cfg)))
    for costly in ("HiP-MDP", "PCA"):  # not played (the registry's default): a cheaper run
        monkeypatch.setitem(methods.REGISTRY, costly,
                            dataclasses.replace(methods.REGISTRY[costly], default=False))
    # navigation's quick run at tiny budgets, with a two-instance panel from the prior
    spec = dataclasses.replace(nav_exp.SPEC, config=TINY, panel_seed=7, quick_panel_size=2)
    doc = run_experiment(spec, ["--quick", "--out", str(tmp_path), "--no-progress"])
    for part in (doc, doc["panel"]):
        sc = scores_of(part)
        assert NAME in part["methods"] and NAME in sc.methods and f"DPT - {NAME}" in sc.paired
        assert sc.methods[NAME].lo <= sc.methods[NAME].mean <= sc.methods[NAME].hi
    table = (tmp_path / "table.md").read_text()
    rows = [line for line in table.splitlines() if line.startswith(f"| {NAME} |")]
    assert len(rows) == 2  # Table 1's row and the panel's line
    assert f"{scores_of(doc).methods[NAME].mean:.3f}" in rows[0]
    assert any(line.startswith(NAME) for line in report.summary(doc).splitlines())
    assert NAME in figures._curve_methods(doc)
    assert NAME in figures._panel_series(scores_of(doc["panel"]))
