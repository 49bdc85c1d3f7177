"""A HiP-MDP domain as Algorithm 1 sees it: the family, its training and test instances, and the
reward function the model-based baseline scores simulated transitions with."""

from __future__ import annotations

import dataclasses
from typing import Any

from dpt_jax.envs.core import Environment, index_tree
from dpt_jax.transfer.model_env import ModelReward

PyTree = Any


@dataclasses.dataclass(frozen=True)
class Domain:
    """Training and test instances of one environment family."""

    name: str
    """Short name used in file names and reports (``hiv``, ``acrobot``, ``navigation``)."""
    env: Environment
    """The environment family."""
    train_params: PyTree
    """Hidden parameters of the batch (training) instances, leading axis n_train."""
    train_names: tuple[str, ...]
    """One name per training instance."""
    test_params: PyTree
    """Hidden parameters of the new (test) instances, leading axis n_test."""
    test_names: tuple[str, ...]
    """One name per test instance."""
    model_reward: ModelReward
    """Reward and termination from observations, for simulated (BNN) transitions."""
    normalize_rewards: bool = False
    """Standardize rewards per instance (random-policy mean and std) inside the DDQN learner."""
    model_reward_id: str | None = None
    """The name :attr:`model_reward` enters stage keys by (change it when the function changes);
    None: a stage that reads the model reward is not cached."""

    def __post_init__(self) -> None:
        for field, params, names in (
            ("train", self.train_params, self.train_names),
            ("test", self.test_params, self.test_names),
        ):
            n = _leading(params)
            if n != len(names):
                raise ValueError(f"{field}_names has {len(names)} names for {n} instances")

    def cache_identity(self) -> dict[str, Any]:
        """What a stage's key hashes of the domain: every field but the name (a label), the
        model reward by its name (:class:`~dpt_jax.artifacts.Uncacheable` without one)."""
        from dpt_jax.artifacts import Uncacheable

        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        del fields["name"]
        if fields.pop("model_reward") is not None:
            if self.model_reward_id is None:
                raise Uncacheable(f"domain {self.name!r}: its model_reward has no "
                                  "model_reward_id (the name it enters stage keys by)")
        return fields

    @property
    def num_train(self) -> int:
        """Number of training instances."""
        return len(self.train_names)

    @property
    def num_test(self) -> int:
        """Number of test instances."""
        return len(self.test_names)

    def test_instance(self, i: int) -> PyTree:
        """Parameters of test instance ``i``."""
        return index_tree(self.test_params, i)


def _leading(tree: PyTree) -> int:
    import jax

    leaves = jax.tree_util.tree_leaves(tree)
    return int(leaves[0].shape[0]) if leaves else 0
