"""The three HiP-MDP domains of the paper as :class:`Domain` objects, with their default instances.
:func:`make_domain` builds the :class:`Domain` of any other family (docs/new_family.md).

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferfamiliespy
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dpt_jax.envs import acrobot, hiv, navigation
from dpt_jax.envs.core import Environment, stack_trees
from dpt_jax.learn.double_q import DDQNConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.model_env import ModelReward
from dpt_jax.validation import check_int

HIV_SAMPLE_SEED = 20180
"""Seed of the HIV training patients drawn from the prior (the default batch's 4 and more)."""
HIV_NUM_TRAIN = 10
"""The paper's HIV batch: the 6 presets and 4 draws from the prior."""
HIV_DEFAULT_DRAWS = 4
"""Draws of the default batch, made in one call (``sample_params(key(HIV_SAMPLE_SEED), 4)``)."""
ACROBOT_SAMPLE_SEED = 20184
"""Seed of the Acrobot training instances drawn from the prior past the training presets."""
ACROBOT_NUM_TRAIN = 8
"""The default Acrobot batch: presets 0-7 (presets 8 and 9 are its default test instances)."""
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
FAMILY_TEST_SEED = 20186
"""Seed of :func:`make_domain`'s test draws when ``test_params`` is a count (other families)."""
FAMILY_PANEL_SEED = 20192
"""Seed of the reported panel of other families (``python -m experiments.gymnax``)."""
VALIDATION_TEST_SEED = 777
"""The test seed settings are chosen on (``--num-test 20 --test-seed 777``): validation only."""
NAV_STUCK = 0.05
"""Navigation model reward: a predicted move shorter than this counts as invalid (-5)."""

# The experts' Double DQNs on a 2-core CPU budget: (128, 128) instead of the paper's (256, 512)
# (docs/results.md#deviations-from-the-paper).
HIV_EXPERT_DDQN = DDQNConfig(
    hidden=(128, 128), num_episodes=200, eps_decay=0.99, normalize_rewards=True,
    reward_transform="symlog", buffer_capacity=40_000,
)
"""HIV's experts: symlog learning rewards; the paper's 500 episodes scored lower on the 20
validation patients (docs/studies/hiv_expert_budget.md)."""
ACROBOT_EXPERT_DDQN = DDQNConfig(
    hidden=(128, 128), num_episodes=150, eps_decay=0.98, buffer_capacity=60_000
)
"""Acrobot's experts: 150 episodes per instance."""
NAV_EXPERT_DDQN = DDQNConfig(
    hidden=(128, 128), num_episodes=300, eps_decay=0.99, buffer_capacity=30_000
)
"""Navigation's experts: 300 episodes per instance."""


@functools.cache
def _env(kind: type) -> Environment:
    """One environment object per family: every domain built from it (seeds, batch sizes,
    panels) shares it, so the jitted test-phase methods keyed by it compile once."""
    return kind()


def _seed(test_seed: int | None, default: int) -> int:
    """The seed of a ``num_test`` draw: ``test_seed`` when given, else the domain's fixed one."""
    return default if test_seed is None else int(test_seed)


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


def prior_draws(env: Any, seed: int, count: int, first_block: int = 0) -> Any:
    """``count`` training instances drawn from ``env``'s prior, nested across counts.

    Draws ``0 .. first_block - 1`` come from one call, ``env.sample_params(key(seed),
    first_block)``; draw ``j >= first_block`` is ``env.sample_params(fold_in(key(seed), j), 1)``.
    So a batch of ``n`` draws is a prefix of any larger one.
    """
    key = jax.random.key(seed)
    rows = []
    if first_block and count:
        block = env.sample_params(key, first_block)
        rows += [jax.tree_util.tree_map(lambda x, i=i: x[i], block) for i in range(first_block)]
    rows += [
        jax.tree_util.tree_map(lambda x: x[0], env.sample_params(jax.random.fold_in(key, j), 1))
        for j in range(first_block, count)
    ]
    return _stack(rows[:count])


def training_batch(
    env: Any,
    num_train: int,
    presets: Any,
    preset_names: Sequence[str],
    seed: int,
    *,
    first_block: int = 0,
    prior: bool = True,
    what: str = "",
) -> tuple[Any, tuple[str, ...]]:
    """The first ``num_train`` of ``presets``, then draws from the prior (``sampled_j``).

    ``prior=False`` refuses a ``num_train`` beyond the presets (a ValueError naming both).
    """
    check_int("num_train", num_train, 1)
    available = len(preset_names)
    if num_train > available and not prior:
        raise ValueError(
            f"num_train={num_train} exceeds the {available} {what}training presets and prior "
            "draws are off; allow them (drop --presets-only) or ask for at most "
            f"{available}"
        )
    take = min(num_train, available)
    train = jax.tree_util.tree_map(lambda x: x[:take], presets)
    names = tuple(preset_names[:take])
    extra = num_train - take
    if extra:
        draws = prior_draws(env, seed, extra, min(first_block, extra))
        train = _cat(train, draws)
        names += tuple(f"sampled_{j}" for j in range(extra))
    return train, names


def hiv_domain(
    num_test: int | None = None,
    instances: list[dict] | None = None,
    test_seed: int | None = None,
    *,
    num_train: int = HIV_NUM_TRAIN,
    prior: bool = True,
) -> Domain:
    """``num_train`` training patients (default 10: the 6 presets and 4 draws from the prior;
    fewer than 6 takes the first presets); 2 test patients (or ``num_test`` drawn with
    ``test_seed``, or given). ``prior=False``: presets only (a ValueError past 6)."""
    env = _env(hiv.HIV)
    train, train_names = training_batch(
        env, num_train, env.presets(), env.preset_names(), HIV_SAMPLE_SEED,
        first_block=HIV_DEFAULT_DRAWS, prior=prior, what="HIV ",
    )
    if instances is not None:
        test = _stack([hiv.HIVParams().perturb(e["perturbation"]) for e in instances])
        test_names = [e["name"] for e in instances]
    else:
        test = 2 if num_test is None else num_test
        test_names = [f"new_patient_{i}" for i in range(test)]
    return make_domain(
        env, train, test, name="hiv", model_reward=hiv_model_reward, train_names=train_names,
        test_names=test_names, test_seed=_seed(test_seed, HIV_TEST_SEED), normalize_rewards=True,
        model_reward_id="hiv",
    )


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
    *,
    num_train: int = ACROBOT_NUM_TRAIN,
    prior: bool = True,
) -> Domain:
    """``num_train`` training instances (default the first 8 presets; past them, draws from the
    prior); presets 8 and 9 (or ``num_test`` draws) for testing, never trained on.
    ``prior=False``: presets only (a ValueError past 8)."""
    env = _env(acrobot.Acrobot)
    presets = env.presets()
    names = env.preset_names()
    usable = jax.tree_util.tree_map(lambda x: x[:ACROBOT_NUM_TRAIN], presets)
    train, train_names = training_batch(
        env, num_train, usable, names[:ACROBOT_NUM_TRAIN], ACROBOT_SAMPLE_SEED, prior=prior,
        what="Acrobot (presets 8 and 9 are its test instances) ",
    )
    if instances is not None:
        test = _stack([acrobot.AcrobotParams().perturb(e["perturbation"]) for e in instances])
        test_names = [e["name"] for e in instances]
    elif num_test is not None:
        test, test_names = num_test, [f"new_acrobot_{i}" for i in range(num_test)]
    else:
        test = jax.tree_util.tree_map(lambda x: x[8:10], presets)
        test_names = names[8:10]
    return make_domain(
        env, train, test, name="acrobot", model_reward=acrobot_model_reward,
        train_names=train_names, test_names=test_names,
        test_seed=_seed(test_seed, ACROBOT_TEST_SEED), model_reward_id="acrobot",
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
    env = _env(navigation.Navigation)
    train = env.presets()
    names = env.preset_names()
    if instances is not None:
        test = navigation.NavParams(
            theta=jnp.asarray([e["theta"] for e in instances], jnp.int32),
            beta=jnp.full((len(instances),), navigation.DEFAULT_BETA, jnp.float32),
        )
        test_names = [e["name"] for e in instances]
    elif num_test is not None:
        test = env.sample_params(jax.random.key(_seed(test_seed, NAV_TEST_SEED)), num_test)
        test_names = [f"new_theta{int(t)}_{i}" for i, t in enumerate(np.asarray(test.theta))]
    else:
        test, test_names = train, names
    return make_domain(
        env, train, test, name="navigation", model_reward=navigation_model_reward,
        train_names=names, test_names=test_names, model_reward_id="navigation",
    )


# ---------------------------------------------------------------------------------------------
# Any other family

_ENV_ATTRIBUTES = ("num_actions", "obs_dim", "max_steps", "default_params", "reset", "step")


def make_domain(
    env: Environment,
    train_params: Any,
    test_params: Any,
    *,
    name: str | None = None,
    model_reward: ModelReward | None = None,
    train_names: Sequence[str] | None = None,
    test_names: Sequence[str] | None = None,
    test_seed: int = FAMILY_TEST_SEED,
    normalize_rewards: bool = False,
    model_reward_id: str | None = None,
) -> Domain:
    """A :class:`Domain` of any family, for :func:`dpt_jax.transfer.pipeline.run`.

    Args:
        env: the family (an :class:`~dpt_jax.envs.core.Environment`).
        train_params: the training instances, a batch of ``env.default_params`` (leading axis),
            or a count ``n``: the first ``n`` of ``env.presets()``.
        test_params: the test instances, a batch, or a count ``n``: ``n`` draws of
            ``env.sample_params`` with ``test_seed``.
        name: the domain's name in reports and checkpoint keys (default ``env.name``).
        model_reward: ``(obs, action, next_obs) -> (reward, terminated)`` for the HiP-MDP
            baseline's simulated episodes (default ``env.model_reward``; a ValueError if neither).
        train_names, test_names: one name per instance (default the preset names for a count of
            presets, else ``train_0``, ... and ``test_0``, ...).
        test_seed: the seed of a counted test draw.
        normalize_rewards: the DDQNs learn from per-instance standardized rewards (as HIV's).
        model_reward_id: the name the model reward enters the test stage's key by (default
            ``env.model_reward_id`` where the reward is the env's; None: that stage is not cached).
    """
    missing = [a for a in _ENV_ATTRIBUTES if not hasattr(env, a)]
    if missing:
        raise ValueError(
            f"env {type(env).__name__} lacks {missing}: a family is an Environment with "
            f"{', '.join(_ENV_ATTRIBUTES)} (dpt_jax.envs.core)"
        )
    name = name or getattr(env, "name", None) or type(env).__name__
    if model_reward is None:
        model_reward_id = model_reward_id or getattr(env, "model_reward_id", None)
        model_reward = getattr(env, "model_reward", None)  # a GymnaxFamily raises its own error
        if model_reward is None:
            raise ValueError(
                f"{type(env).__name__} has no model_reward: pass make_domain(..., model_reward=fn)"
                ", fn(obs, action, next_obs) -> (reward, terminated), the reward the HiP-MDP "
                "baseline scores its simulated transitions with"
            )
    if not callable(model_reward):
        raise ValueError(f"model_reward must be callable, got {model_reward!r}")

    if isinstance(train_params, (int, np.integer)) and not isinstance(train_params, bool):
        n = int(train_params)
        check_int("train_params (a count of presets)", n, 1, env.num_presets)
        train_params = jax.tree_util.tree_map(lambda x: x[:n], env.presets())
        if train_names is None and hasattr(env, "preset_names"):
            train_names = list(env.preset_names())[:n]
    if isinstance(test_params, (int, np.integer)) and not isinstance(test_params, bool):
        check_int("test_params (a count of prior draws)", test_params, 1)
        test_params = env.sample_params(jax.random.key(test_seed), int(test_params))
    names = {}
    for field, params, given in (
        ("train", train_params, train_names), ("test", test_params, test_names)
    ):
        n = _batch_size(env, params, f"{field}_params")
        default = tuple(f"{field}_{i}" for i in range(n))
        names[field] = default if given is None else tuple(given)
        if len(set(names[field])) != len(names[field]):
            raise ValueError(f"{field}_names must be unique, got {list(names[field])}")
    return Domain(
        name, env, train_params, names["train"], test_params, names["test"], model_reward,
        normalize_rewards, model_reward_id,
    )


def _batch_size(env: Environment, params: Any, where: str) -> int:
    """The leading axis of a batch of ``env.default_params``, or a ValueError saying what is off."""
    like = env.default_params
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(like):
        raise ValueError(
            f"{where} must be a batch of {type(like).__name__} (env.default_params's type) "
            f"with a leading instance axis, got {type(params).__name__}"
        )
    sizes = set()
    for leaf, one in zip(
        jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(like), strict=True
    ):
        shape, single = np.shape(leaf), np.shape(one)
        if len(shape) != len(single) + 1 or shape[1:] != single:
            raise ValueError(
                f"{where}: leaves must have a leading instance axis on {type(like).__name__}'s "
                f"shapes (a single instance? stack it: dpt_jax.envs.core.stack_trees([p])), got "
                f"shape {shape} for one of shape {single}"
            )
        sizes.add(shape[0])
    if len(sizes) != 1 or 0 in sizes:
        raise ValueError(f"{where}: every leaf needs the same number (>= 1) of instances")
    return sizes.pop()
