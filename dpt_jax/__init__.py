"""dpt_jax: Direct Policy Transfer via Hidden Parameter MDPs (Yao et al. 2018) in JAX.

Importing the package registers the Gymnasium environments ``dpt_jax/HIV-v0``,
``dpt_jax/Acrobot-v0`` and ``dpt_jax/Navigation-v0``.
"""

from dpt_jax.envs.registration import register_gymnasium_envs

__version__ = "0.1.0"

register_gymnasium_envs()

__all__ = ["__version__", "register_gymnasium_envs"]
