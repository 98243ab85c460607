"""vrbfn_jax: Visual Radial Basis Function Network features + PPO, in JAX/Flax.

Data flow, one update: ``envs`` (host, numpy frames) -> ``bridge`` (frames in, actions out) ->
``agent`` (a method's features: ``extract`` for VRBFN, ``cnn`` / ``resnet`` for the baselines;
then the ``networks``' heads) -> ``rollout`` (one rollout of T steps, its storage on the device)
-> ``ppo.update`` (GAE and the loss of ``losses``) -> ``train`` (the host loop: metrics,
checkpoints in ``rundir``, the test episodes of ``evaluate``). ``config.resolve`` derives what a
run needs once; ``record`` and ``lock`` keep every result's record and one writer per run.
"""

from vrbfn_jax import extract

__version__ = "0.1.0"
__all__ = ["extract", "__version__"]
