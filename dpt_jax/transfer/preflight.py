"""The experts' pre-flight check: did any expert learn, before the rest of the batch phase?

Design notes: docs/design_notes/transfer.md#dpt_jaxtransferpreflightpy
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dpt_jax.learn import ddqn
from dpt_jax.transfer import play
from dpt_jax.transfer.domain import Domain

PyTree = Any
EPISODES = 5
"""Episodes per training instance of each of the check's policies."""
RULE = (
    "the expert's mean return beats random's and the best constant action's by more than the "
    "standard error of the difference of means over the episodes"
)


class ExpertsDidNotLearn(RuntimeError):
    """No training expert beats both random actions and the best constant action by more than
    the standard error of each difference (:attr:`ExpertPreflight.learned`)."""


@dataclasses.dataclass(frozen=True)
class ExpertPreflight:
    """Per training instance: the expert's greedy return and the two trivial references'."""

    names: tuple[str, ...]
    """The training instances."""
    greedy: np.ndarray
    """(n,) the expert's mean greedy return on its own instance (NaN where an episode faulted)."""
    random: np.ndarray
    """(n,) uniformly random actions' mean return (NaN where an episode faulted)."""
    best_constant: np.ndarray
    """(n,) the best mean return of always taking one action, over the actions whose episodes
    never faulted (-inf when every action faulted)."""
    best_constant_action: np.ndarray
    """(n,) int, that action (-1 when every action faulted)."""
    greedy_se: np.ndarray
    """(n,) the standard error of ``greedy`` over the episodes (sample std / sqrt(episodes))."""
    random_se: np.ndarray
    """(n,) that of ``random``."""
    best_constant_se: np.ndarray
    """(n,) that of ``best_constant`` (0 when every action faulted)."""
    constant_faulted: np.ndarray
    """(n, num_actions) bool: the constant actions with a faulted episode (left out of the best)."""
    episodes: int = EPISODES
    """Episodes of each policy per instance."""

    @property
    def margin_random(self) -> np.ndarray:
        """(n,) the standard error of greedy's mean minus random's (independent episodes)."""
        return np.hypot(self.greedy_se, self.random_se)

    @property
    def margin_constant(self) -> np.ndarray:
        """(n,) the standard error of greedy's mean minus the best constant action's."""
        return np.hypot(self.greedy_se, self.best_constant_se)

    @property
    def learned(self) -> np.ndarray:
        """(n,) bool: the expert's mean return beats both references' by more than the
        standard error of each difference (:data:`RULE`; a NaN never does)."""
        with np.errstate(invalid="ignore"):
            return (self.greedy - self.random > self.margin_random) & (
                self.greedy - self.best_constant > self.margin_constant
            )

    def to_json(self) -> dict[str, Any]:
        """results.json's ``preflight``: one row per instance, non-finite values as null."""

        def num(x: float) -> float | None:
            return float(x) if np.isfinite(x) else None

        rows = [
            {"name": name, "greedy_return": num(g), "greedy_se": num(gs),
             "random_return": num(r), "random_se": num(rs), "best_constant_return": num(c),
             "best_constant_se": num(cs), "best_constant_action": int(a),
             "constant_faulted_actions": [int(b) for b in np.flatnonzero(f)], "learned": bool(ok)}
            for name, g, gs, r, rs, c, cs, a, f, ok in zip(
                self.names, self.greedy, self.greedy_se, self.random, self.random_se,
                self.best_constant, self.best_constant_se, self.best_constant_action,
                self.constant_faulted, self.learned, strict=True,
            )
        ]  # fmt: skip
        return {"episodes": self.episodes, "rule": RULE, "learned": int(self.learned.sum()),
                "instances": rows}  # fmt: skip

    def summary(self) -> str:
        """One line: how many experts learned, and the best one against its references (means
        ± standard errors over the episodes)."""
        n, ok = len(self.names), int(self.learned.sum())
        with np.errstate(invalid="ignore"):  # in margins of standard errors
            margin = np.minimum(
                (self.greedy - self.random) - self.margin_random,
                (self.greedy - self.best_constant) - self.margin_constant,
            )
        i = int(np.nanargmax(margin)) if np.isfinite(margin).any() else 0
        pm = lambda m, se: f"{_fmt(m)} ± {_fmt(se)}"  # noqa: E731
        return (
            f"{ok} of {n} experts beat random and the best constant action on their own "
            f"instance by more than the standard error of the difference (best margin: "
            f"{self.names[i]}, greedy {pm(self.greedy[i], self.greedy_se[i])} vs random "
            f"{pm(self.random[i], self.random_se[i])}, constant "
            f"{pm(self.best_constant[i], self.best_constant_se[i])}; ± standard errors over "
            f"{self.episodes} episodes)"
        )


def check_experts(
    domain: Domain, q_params: PyTree, config: ddqn.DDQNConfig, key: jax.Array,
    episodes: int = EPISODES,
) -> ExpertPreflight:
    """Each training expert (``q_params``, leading axis n, networks of ``config``) greedy on its
    own instance, random actions and every constant action there: ``episodes`` episodes each
    (:func:`~dpt_jax.transfer.play.player`). ``key`` is the check's own (the pipeline's:
    ``keys.preflight_key``); ``episodes`` at least 2 (a standard error needs two)."""
    if episodes < 2:
        raise ValueError(f"episodes must be >= 2 (a standard error needs two), got {episodes}")
    env, n = domain.env, domain.num_train
    k_greedy, k_random, k_const = jax.random.split(key, 3)
    split = lambda k: jax.random.split(k, n * episodes).reshape(n, episodes)  # noqa: E731
    params = domain.train_params
    greedy = play.player(env, ddqn.GreedyAct(config.hidden, env.num_actions))
    g, gf = (np.asarray(x) for x in greedy(q_params, split(k_greedy), params))
    rand = play.player(env, play.Uniform(env.num_actions), policy_axes=None)
    r, rf = (np.asarray(x) for x in rand(None, split(k_random), params))
    const = play.player(env, play.constant, policy_axes=None)  # one action on every instance
    out = [const(jnp.int32(a), split(k), params)
           for a, k in enumerate(jax.random.split(k_const, env.num_actions))]
    c, cf = (np.stack([np.asarray(o[i]) for o in out]) for i in (0, 1))  # (A, n, E)
    best = [best_constant(c[:, i], cf[:, i]) for i in range(n)]  # (A, E) per instance
    mean_or_nan = lambda x, f: np.where(f.any(-1), np.nan, x.mean(-1))  # noqa: E731
    se_or_nan = lambda x, f: np.where(f.any(-1), np.nan, standard_error(x))  # noqa: E731
    action = np.array([-1 if a is None else a for _, a, _ in best], np.int64)
    const_se = np.array([0.0 if a < 0 else standard_error(c[a, i]) for i, a in enumerate(action)])
    return ExpertPreflight(
        names=tuple(domain.train_names),
        greedy=mean_or_nan(g, gf),
        random=mean_or_nan(r, rf),
        best_constant=np.array([-np.inf if v is None else v for v, _, _ in best]),
        best_constant_action=action,
        greedy_se=se_or_nan(g, gf),
        random_se=se_or_nan(r, rf),
        best_constant_se=const_se,
        constant_faulted=cf.any(axis=-1).T,
        episodes=episodes,
    )


def standard_error(returns: np.ndarray) -> np.ndarray:
    """The standard error of the mean over the last axis (episodes): the sample standard
    deviation (n - 1) over sqrt(n)."""
    x = np.asarray(returns, dtype=float)
    return x.std(axis=-1, ddof=1) / np.sqrt(x.shape[-1])


def require_learned(report: ExpertPreflight, what_to_change: str = "the experts' budget") -> None:
    """Raise :class:`ExpertsDidNotLearn` (a one-line message) when no expert learned
    (:attr:`ExpertPreflight.learned`)."""
    if not report.learned.any():
        raise ExpertsDidNotLearn(
            f"no expert learned: {report.summary()}; raise {what_to_change}, or force the run "
            "on"
        )


def best_constant(
    returns: np.ndarray, faults: np.ndarray
) -> tuple[float | None, int | None, list[int]]:
    """Of the constant-action policies, ``returns`` and ``faults`` (actions, episodes): the best
    mean return and its action among those whose episodes never faulted, and the faulted actions
    (a faulted episode's return is NaN and says nothing; (None, None, all) if every one faulted)."""
    faulted = np.asarray(faults).any(axis=1)
    means = np.where(faulted, -np.inf, np.asarray(returns).mean(axis=1))
    bad = [int(a) for a in np.flatnonzero(faulted)]
    if faulted.all():
        return None, None, bad
    a = int(np.argmax(means))
    return float(means[a]), a, bad


def _fmt(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{x:.4g}"
