"""Gymnasium registration of the HiP-MDP families (entry points resolve lazily)."""

from __future__ import annotations

import gymnasium

GYM_IDS = {"dpt_jax/HIV-v0": "hiv", "dpt_jax/Acrobot-v0": "acrobot",
           "dpt_jax/Navigation-v0": "navigation"}
"""Gymnasium id -> family of :func:`dpt_jax.envs.gym.family_env`."""


def register_gymnasium_envs() -> None:
    """Register every ``dpt_jax/*`` id with Gymnasium (idempotent)."""
    for env_id, family in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point="dpt_jax.envs.gym:family_env", kwargs={"family": family}
            )
