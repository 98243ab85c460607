"""Actor and critic heads on features, and the action distributions they parameterise.

Place in the data flow: features ``float32[..., F]`` (from ``extract``) -> **actor** (logits or a
Gaussian mean) and **critic** (a value), two separate MLPs as in the paper (section 3.2). With
F = 1002 and 128 hidden units, the two heads hold about 257k parameters, the paper's count.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu}


class ActionSpec(NamedTuple):
    """What the actor outputs: ``n`` discrete actions, or an ``n``-dimensional continuous one."""

    kind: Literal["discrete", "continuous"]
    n: int

    @staticmethod
    def of(space) -> ActionSpec:
        """From a gymnasium ``Discrete`` or ``Box`` space."""
        import gymnasium as gym

        if isinstance(space, gym.spaces.Discrete):
            return ActionSpec("discrete", int(space.n))
        if isinstance(space, gym.spaces.Box) and len(space.shape) == 1:
            return ActionSpec("continuous", int(space.shape[0]))
        raise ValueError(f"unsupported action space {space}; allowed: Discrete or 1-D Box")


class Head(nn.Module):
    """Two fully connected layers: ``[..., F] -> hidden -> [..., out]``, orthogonal init.

    ``out_scale`` is the output layer's init gain: 0.01 for a policy (near-uniform at start),
    1.0 for a value, the usual PPO choices (CleanRL, Andrychowicz et al. 2021).
    """

    out: int
    hidden: int = 128
    activation: str = "tanh"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Dense(self.hidden, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(x)
        x = ACTIVATIONS[self.activation](x)
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class Networks(NamedTuple):
    """The two Flax modules: ``actor(x) -> [..., n]`` and ``critic(x) -> [..., 1]``."""

    actor: nn.Module
    critic: nn.Module


def make_networks(spec: ActionSpec, hidden: int = 128, activation: str = "tanh") -> Networks:
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; allowed: {sorted(ACTIVATIONS)}")
    return Networks(
        actor=Head(spec.n, hidden, activation, out_scale=0.01),
        critic=Head(1, hidden, activation, out_scale=1.0),
    )


def embed(trunk: nn.Module | None, trunk_params, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The heads' input and the trunk's auxiliary loss: ``trunk.apply(trunk_params, obs)`` for a
    trainable encoder (frames uint8[B, H, W, C] -> (latent f32[B, L], loss f32[])), or ``obs``
    as given (features f32[B, F]) and 0 when there is none."""
    if trunk is None:
        return obs, jnp.zeros((), jnp.float32)
    return trunk.apply(trunk_params, obs)


def latent(trunk: nn.Module | None, trunk_params, obs: jax.Array) -> jax.Array:
    """The heads' input alone, for acting: :func:`embed`'s first, through ``trunk.encode`` where
    the trunk has one. Such a trunk's auxiliary loss reads parts that acting neither runs nor
    keeps (CNNauto's decoder), so a kept agent holds the encoder's params only."""
    if trunk is None:
        return obs
    if hasattr(trunk, "encode"):
        return trunk.apply(trunk_params, obs, method="encode")
    return trunk.apply(trunk_params, obs)[0]


def param_count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


# ----------------------------------------------------------------------------------------------
# Distributions. ``out`` is the actor's output: logits [..., n] or a Gaussian mean [..., n].
# ``std`` is the Gaussian's scheduled standard deviation (a scalar); ignored for discrete actions.

_LOG_2PI = float(np.log(2.0 * np.pi))


def sample(spec: ActionSpec, out: jax.Array, std: jax.Array, key: jax.Array) -> jax.Array:
    """An action: int32[...] (discrete) or float32[..., n] (continuous)."""
    if spec.kind == "discrete":
        return jax.random.categorical(key, out).astype(jnp.int32)
    return out + std * jax.random.normal(key, out.shape, out.dtype)


def mode(spec: ActionSpec, out: jax.Array) -> jax.Array:
    """The greedy action: the most probable one (discrete) or the mean (continuous)."""
    if spec.kind == "discrete":
        return jnp.argmax(out, axis=-1).astype(jnp.int32)
    return out


def log_prob(spec: ActionSpec, out: jax.Array, std: jax.Array, action: jax.Array) -> jax.Array:
    """log pi(action): float32[...]."""
    if spec.kind == "discrete":
        logp = jax.nn.log_softmax(out, axis=-1)
        return jnp.take_along_axis(logp, action[..., None].astype(jnp.int32), axis=-1)[..., 0]
    z = (action - out) / std
    return jnp.sum(-0.5 * z * z - jnp.log(std) - 0.5 * _LOG_2PI, axis=-1)


def entropy(spec: ActionSpec, out: jax.Array, std: jax.Array) -> jax.Array:
    """Entropy of pi: float32[...]."""
    if spec.kind == "discrete":
        logp = jax.nn.log_softmax(out, axis=-1)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    per_dim = 0.5 + 0.5 * _LOG_2PI + jnp.log(std)
    return jnp.broadcast_to(per_dim * out.shape[-1], out.shape[:-1])
