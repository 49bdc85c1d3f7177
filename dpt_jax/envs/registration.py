"""Gymnasium registration of the HiP-MDP families (entry points resolve lazily)."""

from __future__ import annotations

import gymnasium

GYM_IDS = {
    "dpt_jax/HIV-v0": "dpt_jax.envs.gym:HIVGymEnv",
    "dpt_jax/Acrobot-v0": "dpt_jax.envs.gym:AcrobotGymEnv",
    "dpt_jax/Navigation-v0": "dpt_jax.envs.gym:NavigationGymEnv",
}


def register_gymnasium_envs() -> None:
    """Register every ``dpt_jax/*`` id with Gymnasium (idempotent)."""
    for env_id, entry_point in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry_point)
