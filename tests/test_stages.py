"""Stage cache keys that cannot go stale: every setting and domain field retrains exactly the stages
that read it (the batch phase, the oracle, the checks and the default test set's test phase), read
from the pipeline's own wiring (:func:`dpt_jax.transfer.pipeline.run`, no stage computed)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import jax
import numpy as np

from dpt_jax.artifacts import StageCache
from dpt_jax.transfer import pipeline, stages
from dpt_jax.transfer.config import OracleConfig, TransferConfig
from dpt_jax.transfer.families import hiv_domain, navigation_domain

ALL = {"experts", "bnn", "distill", "pca", "robust", "oracle", "preflight", "checks", "test"}
DOWNSTREAM = {  # who hashes whose key (the oracle reads the experts when it starts from one)
    "experts": {"bnn", "distill", "pca", "oracle", "preflight", "checks", "test"},
    "bnn": {"distill", "checks", "test"}, "distill": {"checks", "test"},
    "pca": {"test"}, "robust": {"test"}, "oracle": {"test"},
    "preflight": set(), "checks": set(), "test": set(),
}
# The test-phase stages hash whole groups: the test phase all of eval and the oracle's key, the
# checks only the acting epsilon (pi acts there as DPT acts).
TEST_PHASE = {"eval": {"test"}, "eval.epsilon": {"test", "checks"}, "oracle": {"oracle", "test"}}
BASE = TransferConfig(oracle=OracleConfig(starts=("expert",)))  # the oracle reads the experts
REFUSED = {"eval.hipmdp_ddqn.num_steps"}  # must stay 0 (tests/test_step_budget.py)
CHOICES = {"loss": ("huber", "mse"), "reward_transform": ("none", "symlog")}


def _changed(name: str, value):
    """Another valid value of a setting."""
    if name in CHOICES:
        return next(c for c in CHOICES[name] if c != value)
    if name == "starts":
        return ("fresh", "expert")
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return 0.5 if value in (0.0, 1.0) else value * 0.9
    if isinstance(value, tuple):
        return (*value, 7)
    if value is None:
        return 3
    raise AssertionError(f"no change rule for {name}={value!r}")


def _leaves(obj, prefix=""):
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", value


def _set(config, path: str, value):
    head, _, rest = path.partition(".")
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: _set(getattr(config, head), rest, value)})


_STUBS = {  # stand-ins for what the pipeline reads between stages
    "experts": lambda view, *a, **k: SimpleNamespace(faults=np.zeros(view.num_train)),
    "preflight": lambda *a, **k: SimpleNamespace(learned=np.ones(1, bool), summary=str),
    "test": lambda *a, **k: {"methods": {}, "gap": (np.zeros(1),) * 4},
}


class _Keys(StageCache):
    """The pipeline's own wiring, no compute: every stage's key, by name."""

    def __init__(self):
        super().__init__(None)
        self.keys: dict[str, str] = {}

    def run(self, name, fn, *args, version=1, **aside):
        stage = super().run(name, _STUBS.get(name, lambda *a, **k: None), *args,
                            version=version)
        self.keys[name] = stage.key
        return stage


def _keys(domain, config, seed=0) -> dict[str, str]:
    cache = _Keys()
    pipeline.run(domain, config, seed=seed, cache=cache, force=True)
    return cache.keys


def _retrained(before: dict, after: dict) -> set[str]:
    return {s for s in before if before[s] != after[s]}


def _expected(path: str) -> set[str]:
    """The stages whose slice holds ``path``'s batch field, and every stage downstream."""
    group, field = path.split(".")[:2]
    if group != "batch":
        return TEST_PHASE.get(f"{group}.{field}", TEST_PHASE[group])
    out = {stage for stage, names in stages.STAGE_FIELDS.items() if field in names}
    while True:
        more = out | {d for s in out for d in DOWNSTREAM[s]}
        if more == out:
            return out
        out = more


def test_every_setting_retrains_exactly_the_stages_whose_slice_holds_it():
    domain = navigation_domain()
    base = _keys(domain, BASE)
    leaves = list(_leaves(BASE))
    assert len(leaves) > 60  # every leaf of the nested config, not a sample
    for path, value in leaves:
        if path in REFUSED:
            continue
        changed = _set(BASE, path, _changed(path.rsplit(".", 1)[-1], value))
        assert _retrained(base, _keys(domain, changed)) == _expected(path), path
    batch_fields = {f.name for f in dataclasses.fields(BASE.batch)}
    assert set().union(*stages.STAGE_FIELDS.values()) == batch_fields  # every field is read


def test_every_domain_field_and_the_seed_retrain_what_read_them():
    domain = hiv_domain()
    base = _keys(domain, BASE)
    other_train = jax.tree_util.tree_map(lambda x: x * 1.01, domain.train_params)
    other_test = jax.tree_util.tree_map(lambda x: x * 1.01, domain.test_params)
    cases = {
        "train_params": (dataclasses.replace(domain, train_params=other_train), ALL),
        "test_params": (dataclasses.replace(domain, test_params=other_test), {"oracle", "test"}),
        "normalize_rewards": (dataclasses.replace(domain, normalize_rewards=False), ALL),
        "env": (dataclasses.replace(domain, env=type(domain.env)(integrator="rk4")), ALL),
        "name": (dataclasses.replace(domain, name="renamed"), set()),  # a label only
        "model_reward_id": (dataclasses.replace(domain, model_reward_id="hiv v2"), {"test"}),
    }
    for field, (other, expected) in cases.items():
        assert _retrained(base, _keys(other, BASE)) == expected, field
    assert _retrained(base, _keys(domain, BASE, seed=1)) == ALL
    # With fresh starts only the oracle reads no expert: the batch does not key it.
    fresh = BASE.replace(**{"oracle.starts": ("fresh",)})
    snap = fresh.replace(**{"batch.expert_snapshot_episodes": 2})
    assert "oracle" not in _retrained(_keys(domain, fresh), _keys(domain, snap))
    # A model reward without a name: the test stage, which reads it, is not cached.
    unnamed = _keys(dataclasses.replace(domain, model_reward_id=None), BASE)
    assert unnamed["test"] is None and _retrained(base, unnamed) == {"test"}
