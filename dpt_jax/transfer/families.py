"""The three HiP-MDP domains of the paper as :class:`Domain` objects, with their default instances.

- HIV: 10 training patients (the 6 presets and 4 seeded draws from the prior), 2 new test patients
  (seeded draws, as the paper's 2). Rewards are standardized per patient inside the DDQN learner
  (the original code's random-policy statistics); reported returns stay raw.
- Acrobot: the first 8 presets for training; presets 8 and 9 held out for testing.
- Navigation: the two classes theta = 0 and 1 for training and for testing.

Instances are fixed by the constants below, not by the learning seed, so different ``--seed``
values compare learning randomness on the same patients. ``num_test`` draws that many new test
instances from the prior instead (with the domain's fixed seed, or ``test_seed``); ``instances``
gives them explicitly (see :func:`parse_instances`).

Model rewards (for the HiP-MDP baseline's simulated episodes) score predicted observations with the
known reward function: HIV's exactly (the observation is invertible); Acrobot's with the nominal
link lengths (the true ones are hidden); navigation's approximately, since validity of a move is
not observable: a predicted displacement shorter than ``NAV_STUCK`` counts as an invalid move.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dpt_jax.envs import acrobot, hiv, navigation
from dpt_jax.envs.core import stack_trees
from dpt_jax.transfer.domain import Domain

HIV_SAMPLE_SEED = 20180
"""Seed of the 4 extra HIV training patients."""
HIV_TEST_SEED = 20181
"""Seed of the HIV test patients."""
ACROBOT_TEST_SEED = 20182
"""Seed of Acrobot test instances drawn with ``num_test``."""
NAV_TEST_SEED = 20183
"""Seed of navigation test instances drawn with ``num_test``."""
HIV_PANEL_SEED = 20190
"""Seed of the reported HIV panel (no setting is chosen on it; validation uses other seeds)."""
ACROBOT_PANEL_SEED = 20191
"""Seed of the reported Acrobot panel."""
VALIDATION_TEST_SEED = 777
"""The test seed settings are chosen on (``--num-test 20 --test-seed 777``): validation only."""
NAV_STUCK = 0.05
"""Navigation model reward: a predicted move shorter than this counts as invalid (-5)."""


def _seed(test_seed: int | None, default: int) -> int:
    """The seed of a ``num_test`` draw: ``test_seed`` when given, else the domain's fixed one."""
    return default if test_seed is None else int(test_seed)


def parse_instances(doc: Any, kind: str) -> list[dict[str, Any]]:
    """Validate a ``--test-instances`` document: a non-empty JSON list of instances.

    HIV and Acrobot entries are ``{"name": str, "perturbation": {field: delta}}``; navigation
    entries are ``{"name": str, "theta": 0 | 1}``. Raises ``ValueError`` naming the bad entry and
    field; builds each instance's parameters, so every check the parameter classes make applies.
    """
    if not isinstance(doc, list) or not doc:
        raise ValueError("expected a non-empty JSON list of instances")
    out = []
    for i, entry in enumerate(doc):
        where = f"instance {i}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
        name = entry.get("name", f"instance_{i}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{where}: 'name' must be a non-empty string")
        where = f"instance {i} ({name!r})"
        if kind == "navigation":
            extra = set(entry) - {"name", "theta"}
            if extra:
                raise ValueError(f"{where}: unknown field(s) {sorted(extra)}; expected 'theta'")
            if "theta" not in entry:
                raise ValueError(f"{where}: missing field 'theta'")
            try:
                navigation.NavParams(theta=entry["theta"])
            except (ValueError, TypeError) as err:
                raise ValueError(f"{where}: {err}") from err
            out.append({"name": name, "theta": int(entry["theta"])})
            continue
        extra = set(entry) - {"name", "perturbation"}
        if extra:
            raise ValueError(f"{where}: unknown field(s) {sorted(extra)}; expected 'perturbation'")
        pert = entry.get("perturbation", {})
        if not isinstance(pert, dict):
            raise ValueError(f"{where}: 'perturbation' must be an object of field: delta")
        base = hiv.HIVParams() if kind == "hiv" else acrobot.AcrobotParams()
        try:
            for field, value in pert.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"perturbation of {field} must be a number, got {value!r}")
            base.perturb(pert)
        except (ValueError, TypeError) as err:
            raise ValueError(f"{where}: {err}") from err
        out.append({"name": name, "perturbation": dict(pert)})
    names = [e["name"] for e in out]
    if len(set(names)) != len(names):
        raise ValueError("instance names must be unique")
    return out


def _stack(rows: list[Any]) -> Any:
    return stack_trees([jax.tree_util.tree_map(jnp.asarray, r) for r in rows])


def _cat(a: Any, b: Any) -> Any:
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), a, b)


# ---------------------------------------------------------------------------------------------
# HIV


def hiv_model_reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array):
    """Exact HIV reward of a predicted observation (inverting the standardized log10)."""
    del obs
    return hiv.reward(hiv.unobserve(next_obs), action), jnp.asarray(False)


def hiv_domain(
    num_test: int | None = None,
    instances: list[dict] | None = None,
    test_seed: int | None = None,
) -> Domain:
    """10 training patients; 2 test patients (or ``num_test`` drawn with ``test_seed``, or given)"""
    env = hiv.HIV()
    extra = env.sample_params(jax.random.key(HIV_SAMPLE_SEED), 4)
    train = _cat(env.presets(), extra)
    train_names = tuple(env.preset_names()) + tuple(f"sampled_{i}" for i in range(4))
    if instances is not None:
        test = _stack([hiv.HIVParams().perturb(e["perturbation"]) for e in instances])
        test_names = tuple(e["name"] for e in instances)
    else:
        n = 2 if num_test is None else num_test
        test = env.sample_params(jax.random.key(_seed(test_seed, HIV_TEST_SEED)), n)
        test_names = tuple(f"new_patient_{i}" for i in range(n))
    return Domain("hiv", env, train, train_names, test, test_names, hiv_model_reward, True)


# ---------------------------------------------------------------------------------------------
# Acrobot


def acrobot_model_reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array):
    """Acrobot reward of a predicted observation with the nominal link lengths."""
    del obs, action
    theta1 = jnp.arctan2(next_obs[1], next_obs[0])
    theta2 = jnp.arctan2(next_obs[3], next_obs[2])
    s = jnp.stack([theta1, theta2, next_obs[4], next_obs[5]])
    return acrobot.reward_and_done(acrobot.AcrobotParams(), s)


def acrobot_domain(
    num_test: int | None = None,
    instances: list[dict] | None = None,
    test_seed: int | None = None,
) -> Domain:
    """The first 8 presets for training; presets 8 and 9 (or ``num_test`` draws) for testing."""
    env = acrobot.Acrobot()
    presets = env.presets()
    names = env.preset_names()
    train = jax.tree_util.tree_map(lambda x: x[:8], presets)
    if instances is not None:
        test = _stack([acrobot.AcrobotParams().perturb(e["perturbation"]) for e in instances])
        test_names = tuple(e["name"] for e in instances)
    elif num_test is not None:
        test = env.sample_params(jax.random.key(_seed(test_seed, ACROBOT_TEST_SEED)), num_test)
        test_names = tuple(f"new_acrobot_{i}" for i in range(num_test))
    else:
        test = jax.tree_util.tree_map(lambda x: x[8:10], presets)
        test_names = tuple(names[8:10])
    return Domain(
        "acrobot", env, train, tuple(names[:8]), test, test_names, acrobot_model_reward, False
    )


# ---------------------------------------------------------------------------------------------
# Navigation


def navigation_model_reward(obs: jax.Array, action: jax.Array, next_obs: jax.Array):
    """Navigation reward of a predicted move (validity approximated by the move's length)."""
    del action
    entered = navigation.in_goal(next_obs) & ~navigation.in_goal(obs)
    stuck = jnp.linalg.norm(next_obs - obs) < NAV_STUCK
    outside = jnp.any(jnp.abs(next_obs) > navigation.BOX)
    reward = jnp.where(
        entered,
        navigation.GOAL_REWARD,
        jnp.where(stuck | outside, navigation.INVALID_REWARD, navigation.STEP_REWARD),
    )
    return reward.astype(jnp.float32), entered


def navigation_domain(
    num_test: int | None = None,
    instances: list[dict] | None = None,
    test_seed: int | None = None,
) -> Domain:
    """Both classes for training and, by default, for testing."""
    env = navigation.Navigation()
    train = env.presets()
    names = tuple(env.preset_names())
    if instances is not None:
        test = navigation.NavParams(
            theta=jnp.asarray([e["theta"] for e in instances], jnp.int32),
            beta=jnp.full((len(instances),), navigation.DEFAULT_BETA, jnp.float32),
        )
        test_names = tuple(e["name"] for e in instances)
    elif num_test is not None:
        test = env.sample_params(jax.random.key(_seed(test_seed, NAV_TEST_SEED)), num_test)
        test_names = tuple(f"new_theta{int(t)}_{i}" for i, t in enumerate(np.asarray(test.theta)))
    else:
        test, test_names = train, names
    return Domain("navigation", env, train, names, test, test_names, navigation_model_reward, False)
