"""Every leaf of :class:`TransferConfig`, set to a non-default value that validation accepts, runs
through the stages that read it (issue 40: ``eval.infer_learning_rate`` passed validation and then
crashed the test phase).

The leaves are enumerated from the dataclasses themselves, so a new field is exercised without
editing this file; its non-default value is derived from its type and default. Leaves that can
share a configuration are grouped: the batch phase's run whole tiny navigation pipelines (``-m
slow``), the test phase's and the oracle's (both read by ``evaluate``) reuse one shared batch
phase (the default suite).
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any

import numpy as np
import pytest

from dpt_jax.learn.bnn import BNNConfig
from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.learn.policy import PolicyConfig
from dpt_jax.transfer import pipeline
from dpt_jax.transfer.batch import train_batch
from dpt_jax.transfer.config import ORACLE_STARTS, BatchConfig, EvalConfig, TransferConfig
from dpt_jax.transfer.evaluate import evaluate
from dpt_jax.transfer.families import navigation_domain
from dpt_jax.transfer.keys import stage_keys
from dpt_jax.transfer.methods import REGISTRY
from experiments import overrides

BASE = TransferConfig(
    batch=BatchConfig(
        ddqn=DDQNConfig(hidden=(8,), num_episodes=2, buffer_capacity=300, batch_size=16,
                        learning_starts=20),
        bnn=BNNConfig(hidden=(6,), latent_dim=2, num_samples=2, num_alternations=1,
                      posterior_steps=3, latent_steps=3, batch_size=16),
        policy=PolicyConfig(hidden=(6,), num_steps=5, batch_size=32),
        expert_rollout_episodes=1, dagger_episodes=1, dagger_steps=3, bnn_max_transitions=100,
    ),
    eval=EvalConfig(
        update_every=10, max_updates=2, infer_steps=2, hipmdp_model_samples=2,
        num_runs=1, hipmdp_ddqn=DDQNConfig(hidden=(8,), num_episodes=1, buffer_capacity=200,
                                           batch_size=16, learning_starts=20),
    ),
)
"""Tiny budgets everywhere: the leaves' alternatives below are derived from these."""

STRING_CHOICES = {"loss": ("huber", "mse"), "reward_transform": ("none", "symlog")}
"""The string leaves' allowed values (their validation's ``check_choice``)."""
NOT_EXERCISED = {
    "eval.hipmdp_ddqn.num_steps": "validation refuses any value but 0: HiP-MDP's plans count "
    "simulated episodes (hipmdp_ddqn.num_episodes)",
}
"""Leaves with no non-default value that validation accepts, and why."""
GROUPS = {"batch": BatchConfig, "eval": EvalConfig, "oracle": type(BASE.oracle)}


def _leaves(obj: Any, prefix: str) -> list[tuple[str, Any, Any]]:
    """``(dotted path, value, type)`` of every leaf under the dataclass ``obj``."""
    hints = typing.get_type_hints(type(obj))
    out = []
    for f in dataclasses.fields(obj):
        value, path = getattr(obj, f.name), f"{prefix}.{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out += _leaves(value, path)
        else:
            out.append((path, value, hints[f.name]))
    return out


def _alternatives(path: str, value: Any, kind: Any) -> list[Any]:
    """Candidate non-default values of one leaf, most natural first."""
    name = path.rsplit(".", 1)[-1]
    args = [a for a in typing.get_args(kind) if a is not type(None)]
    if value is None:  # an optional leaf left unset: set it
        return {int: [2, 1], float: [0.01, 0.5]}[args[0]]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value - 1]
    if isinstance(value, float):
        return [v for v in (value * 0.5, value + 0.05, 0.5, 0.1, value * 2) if v != value]
    if isinstance(value, str):
        return [c for c in STRING_CHOICES[name] if c != value]
    if name == "starts":
        return [("expert",), tuple(ORACLE_STARTS)]
    if isinstance(value, tuple):  # layer widths
        return [tuple(h + 1 for h in value), (*value, 4)]
    raise AssertionError(f"{path}: no rule for a {type(value).__name__} leaf; add one here")


@functools.cache
def _groups(prefixes: tuple[str, ...]) -> tuple[list[dict[str, Any]], set[str]]:
    """The leaves under ``prefixes`` in as few valid configurations as greedy packing finds, and
    the leaves no configuration accepts a non-default value of."""
    combos: list[dict[str, Any]] = []
    refused = set()
    for group in prefixes:
        for path, value, kind in _leaves(getattr(BASE, group), group):
            placed = False
            for combo in [*combos, {}]:
                for candidate in _alternatives(path, value, kind):
                    try:
                        BASE.replace(**{**combo, path: candidate})
                    except ValueError:
                        continue
                    combo[path] = candidate
                    if not any(c is combo for c in combos):
                        combos.append(combo)
                    placed = True
                    break
                if placed:
                    break
            if not placed:
                refused.add(path)
    return combos, refused


def _all_leaves() -> set[str]:
    return {p for g in GROUPS for p, _, _ in _leaves(getattr(BASE, g), g)}


def test_every_leaf_has_a_non_default_value_or_a_reason():
    """Every leaf lands in a configuration that changes it, except the ones NOT_EXERCISED
    explains; a new field that cannot be changed fails here until it is explained."""
    batch, refused_b = _groups(("batch",))
    test, refused_e = _groups(("eval", "oracle"))
    assert refused_b | refused_e == set(NOT_EXERCISED)
    covered = {p for c in batch + test for p in c}
    assert covered | set(NOT_EXERCISED) == _all_leaves()


def _text(value: Any) -> str:
    """``value`` as a user types it after ``--set PATH=``."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value)
    return "none" if value is None else str(value)


def test_every_leaf_is_set_from_the_command_line():
    """Every alternative above, typed as ``--set PATH=TEXT``, gives the configuration it does
    in Python."""
    for combo in _groups(("batch",))[0] + _groups(("eval", "oracle"))[0]:
        for path, value in combo.items():
            typed = [overrides.pair(f"{path}={_text(value)}")]
            assert overrides.apply(BASE, typed) == BASE.replace(**{path: value}), path


def _finite_results(results) -> None:
    for name, m in results.methods.items():
        assert np.all(np.isfinite(np.asarray(m.returns))), name


@pytest.fixture(scope="module")
def shared_batch():
    """One tiny batch phase at BASE, for every test-phase leaf."""
    domain = navigation_domain()
    keys = stage_keys(0)
    return domain, train_batch(domain, BASE.batch, keys.batch)


@pytest.mark.pipeline
@pytest.mark.parametrize("index", range(len(_groups(("eval", "oracle"))[0])))
def test_every_test_phase_and_oracle_leaf_runs(shared_batch, index):
    """Each test-phase and oracle group runs the oracle and every method (and the options)
    from the shared batch phase."""
    domain, (art, stages) = shared_batch
    combo = _groups(("eval", "oracle"))[0][index]
    cfg = BASE.replace(**combo)
    # a group of oracle leaves alone needs the oracle only (the methods read no oracle field)
    include = tuple(REGISTRY) if any(p.startswith("eval.") for p in combo) else ("oracle",)
    results = evaluate(domain, art, cfg, stage_keys(0).default, batch=stages, include=include)
    _finite_results(results)


@pytest.mark.slow  # a whole tiny pipeline per group: about 1 to 2 minutes on a 2-core CPU
@pytest.mark.parametrize("index", range(len(_groups(("batch",))[0])))
def test_every_batch_leaf_runs(index):
    """Each batch-phase group runs a whole tiny pipeline (pre-flight forced: the experts of a
    tiny budget need not learn)."""
    combo = _groups(("batch",))[0][index]
    out = pipeline.run(navigation_domain(), BASE.replace(**combo), seed=0, force=True)
    _finite_results(out.default)
