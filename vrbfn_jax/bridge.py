"""The numpy-to-JAX bridge: host rollout buffers in, a device :class:`ppo.Batch` out.

Place in the data flow: vector env (numpy, host) -> **bridge** -> jitted act / update (JAX).
Host-device traffic goes in whole batches: one transfer of a rollout per update, here, and one of
frames (uint8, 4x less to move than floats) per env step, which the acting loop leaves to its
jitted call (``rollout.HostActing``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from vrbfn_jax import ppo


class RolloutBuffer:
    """Preallocated host arrays for T steps of N envs.

    ``obs`` holds what the learner consumes: features, float32[T, N, F], or for a trainable
    encoder the frames, uint8[T, N, H, W, C] (``obs_shape`` and ``dtype``). ``next_values`` is
    filled at :meth:`finish`: V(s_{t+1}) from the next step's value, or from the real final
    frame where a time limit cut the episode.
    """

    def __init__(
        self, t: int, n: int, obs_shape, dtype=np.float32, action_shape: tuple[int, ...] = ()
    ):
        self.t, self.n = t, n
        obs_shape = (obs_shape,) if isinstance(obs_shape, int) else tuple(obs_shape)
        self.obs = np.zeros((t, n, *obs_shape), dtype)
        self.actions = np.zeros((t, n, *action_shape), np.int32 if not action_shape else np.float32)
        self.log_probs = np.zeros((t, n), np.float32)
        self.values = np.zeros((t + 1, n), np.float32)
        self.rewards = np.zeros((t, n), np.float32)
        self.terminated = np.zeros((t, n), bool)
        self.truncated = np.zeros((t, n), bool)
        self.final_values = np.zeros((t, n), np.float32)

    def add(self, i, obs, action, log_prob, value, reward, terminated, truncated):
        self.obs[i] = obs
        self.actions[i] = action
        self.log_probs[i] = log_prob
        self.values[i] = value
        self.rewards[i] = reward
        self.terminated[i] = terminated
        self.truncated[i] = truncated

    def finish(self, last_value: np.ndarray) -> ppo.Batch:
        """Closes the rollout with V(s_T) and returns it as a device batch of [T, N] arrays."""
        self.values[self.t] = last_value
        next_values = np.where(self.truncated, self.final_values, self.values[1:])
        return ppo.Batch(
            obs=jnp.asarray(self.obs),
            actions=jnp.asarray(self.actions),
            log_probs=jnp.asarray(self.log_probs),
            values=jnp.asarray(self.values[: self.t]),
            rewards=jnp.asarray(self.rewards),
            next_values=jnp.asarray(next_values),
            terminated=jnp.asarray(self.terminated),
            truncated=jnp.asarray(self.truncated),
        )
