"""vrbfn_jax: Visual Radial Basis Function Network features + PPO, in JAX/Flax.

Data flow: envs (host, numpy) -> bridge -> extract (VRBFN) -> networks (actor, critic) -> ppo.
"""

from vrbfn_jax import extract

__version__ = "0.1.0"
__all__ = ["extract", "__version__"]
