"""Where numpy meets JAX: the rollout's storage, and the trees sent to and from actors.

Place in the data flow: vector env (numpy, host) -> **bridge** -> the agent's jitted step ->
**bridge** -> ``ppo.update``. Each array crosses once:

- per env step, the frames (uint8[N, H, W, C], numpy) go into the agent's jitted step and the
  actions come out (:meth:`RolloutBuffer.act`); what the step also makes (the heads' inputs, the
  log-probs and values) stays on the device, written into :class:`Storage` by a second jitted
  call that donates it, so that it is updated in place. (A write inside the step itself would
  let XLA fuse the extraction with it, and round the features otherwise.)
- the envs' rewards and flags gather in host arrays and cross once per rollout, in
  :meth:`RolloutBuffer.finish`, which closes the rollout into a device :class:`ppo.Batch`
  (``next_values`` made there, on the device, where GAE reads them);
- an actor process sends its part of a rollout as one host tree (:func:`to_host`), and the
  trainer joins the parts and moves them to its device once (:func:`join`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import ppo


@flax.struct.dataclass
class Storage:
    """What the agent's steps write during one rollout of T steps of N envs, on the device.

    Attributes:
      obs: [T, N, ...] the heads' inputs: features float32[T, N, F], or uint8 frames for a
        trainable encoder.
      actions: int32[T, N] or float32[T, N, n].
      log_probs: float32[T, N].
      values: float32[T + 1, N]; row T is V of the frames after the last step.
      final_values: float32[T, N], V of an episode's real last frame where a time limit cut it
        (read only where ``truncated``).
    """

    obs: jax.Array
    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    final_values: jax.Array


@functools.partial(jax.jit, donate_argnums=0)
def write(storage: Storage, t, obs, action, log_prob, value) -> Storage:
    """Row t of ``storage`` from one step's outputs ([N, ...] each), in place."""
    return storage.replace(
        obs=storage.obs.at[t].set(obs),
        actions=storage.actions.at[t].set(action),
        log_probs=storage.log_probs.at[t].set(log_prob),
        values=storage.values.at[t].set(value),
    )


@functools.partial(jax.jit, donate_argnums=0)
def write_final(storage: Storage, t, value) -> Storage:
    """V of the real last frames of step t (f32[N]), for the episodes a time limit cut there."""
    return storage.replace(final_values=storage.final_values.at[t].set(value))


@functools.partial(jax.jit, donate_argnums=0)
def write_last(storage: Storage, value) -> Storage:
    """V of the frames after the rollout's last step (f32[N]), its bootstrap."""
    return storage.replace(values=storage.values.at[-1].set(value))


def _empty(t: int, n: int, inputs: jax.ShapeDtypeStruct, actions: jax.ShapeDtypeStruct):
    f32 = jnp.float32
    return Storage(
        obs=jnp.zeros((t, n, *inputs.shape), inputs.dtype),
        actions=jnp.zeros((t, n, *actions.shape), actions.dtype),
        log_probs=jnp.zeros((t, n), f32),
        values=jnp.zeros((t + 1, n), f32),
        final_values=jnp.zeros((t, n), f32),
    )


_empty_jit = jax.jit(_empty, static_argnums=(0, 1, 2, 3))


@jax.jit
def _bootstrap(values, final_values, truncated):
    """V(s_t) and V(s_{t+1}) of every step, [T, N] each; V of the real final frame where a time
    limit cut the episode. The storage's other rows go into the batch as they are, uncopied."""
    return values[:-1], jnp.where(truncated, final_values, values[1:])


class RolloutBuffer:
    """One rollout of T steps of N envs: :class:`Storage` on the device, the envs' rewards and
    flags on the host.

    Args:
      t, n: T and N.
      inputs: shape and dtype of the heads' input of one env step (features or a frame).
      actions: shape and dtype of one env's action (``()`` int32, or ``(n,)`` float32).

    Per step: :meth:`act` (the actions come back, the rest is stored), the envs' step,
    :meth:`add`, and :meth:`final` where a time limit cut an episode; then :meth:`finish`.
    """

    def __init__(self, t: int, n: int, inputs: jax.ShapeDtypeStruct, actions: jax.ShapeDtypeStruct):
        self.t, self.n, self.inputs, self.actions = t, n, inputs, actions
        self.storage = None

    def start(self) -> None:
        """Fresh arrays: the last rollout's became its batch."""
        t, n = self.t, self.n
        self.rewards = np.zeros((t, n), np.float32)
        self.terminated = np.zeros((t, n), bool)
        self.truncated = np.zeros((t, n), bool)
        shape = lambda s: jax.ShapeDtypeStruct(tuple(s.shape), np.dtype(s.dtype))  # hashable
        self.storage = _empty_jit(self.t, self.n, shape(self.inputs), shape(self.actions))

    def act(self, policy_step: Callable, *args, t: int) -> np.ndarray:
        """``policy_step(*args) -> (actions, log_probs, values, inputs)``, written into row t;
        the actions as numpy. The frames among ``args`` go in as numpy, moved by the jitted
        call itself: a transfer of their own would be one more call per step."""
        action, log_prob, value, x = policy_step(*args)
        self.storage = write(self.storage, np.int32(t), x, action, log_prob, value)
        return np.asarray(action)

    def final(self, value_of: Callable, *args, t: int) -> None:
        """``value_of(*args)``: the values of step t's real last frames."""
        self.storage = write_final(self.storage, np.int32(t), value_of(*args))

    def add(self, t: int, reward, terminated, truncated) -> None:
        self.rewards[t] = reward
        self.terminated[t] = terminated
        self.truncated[t] = truncated

    def finish(self, value_of: Callable, *args) -> ppo.Batch:
        """``value_of(*args)`` is V(s_T); returns the rollout as a device batch."""
        storage, self.storage = write_last(self.storage, value_of(*args)), None
        rewards, terminated, truncated = to_device((self.rewards, self.terminated, self.truncated))
        values, next_values = _bootstrap(storage.values, storage.final_values, truncated)
        return ppo.Batch(
            obs=storage.obs,
            actions=storage.actions,
            log_probs=storage.log_probs,
            values=values,
            rewards=rewards,
            next_values=next_values,
            terminated=terminated,
            truncated=truncated,
        )


def to_host(tree):
    """A pytree of device arrays as numpy (to pickle it to another process)."""
    return jax.device_get(tree)


def to_device(tree):
    """A pytree of numpy arrays (from another process) on this process's device."""
    return jax.device_put(tree)


def join(parts: list[ppo.Batch]) -> ppo.Batch:
    """Actors' host batches of [T, N/W] -> one device batch of [T, N], their columns in order."""
    return to_device(jax.tree.map(lambda *cols: np.concatenate(cols, axis=1), *parts))
