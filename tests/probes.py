"""Probe environments (in the style of rejax's) and a tiny rollout loop, all pure JAX.

Each probe is batched over B envs and autoresets. ``step`` returns the observation the next
step starts from, and ``real_next`` (the real s_{t+1}, the final one where an episode ended),
from which the loop takes ``next_values`` exactly as the training loop will.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vrbfn_jax import ppo


class Step(NamedTuple):
    state: jax.Array
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    real_next: jax.Array


class Probe(NamedTuple):
    obs_dim: int
    reset: callable  # (B) -> (state, obs)
    step: callable  # (state, action) -> Step


def _ones(b):
    return jnp.ones((b, 1), jnp.float32)


def one_step_reward_one() -> Probe:
    """One step, reward 1, terminal: V = 1."""
    return Probe(
        1,
        lambda b: (jnp.zeros(b), _ones(b)),
        lambda s, a: Step(
            s,
            _ones(len(s)),
            jnp.ones(len(s)),
            jnp.ones(len(s), bool),
            jnp.zeros(len(s), bool),
            _ones(len(s)),
        ),
    )


def two_steps() -> Probe:
    """Obs one-hot(t); reward 1 only at the end of the 2nd step: V(s0) = gamma, V(s1) = 1."""
    onehot = lambda t: jax.nn.one_hot(t, 2)

    def step(t, a):
        last = t == 1
        nxt = jnp.where(last, 0, t + 1)
        return Step(
            nxt,
            onehot(nxt),
            last.astype(jnp.float32),
            last,
            jnp.zeros_like(last),
            onehot(jnp.minimum(t + 1, 1)),
        )

    return Probe(2, lambda b: (jnp.zeros(b, jnp.int32), onehot(jnp.zeros(b, jnp.int32))), step)


def bandit() -> Probe:
    """One step; action 1 pays 1, action 0 pays 0."""
    return Probe(
        1,
        lambda b: (jnp.zeros(b), _ones(b)),
        lambda s, a: Step(
            s,
            _ones(len(s)),
            (a == 1).astype(jnp.float32),
            jnp.ones(len(s), bool),
            jnp.zeros(len(s), bool),
            _ones(len(s)),
        ),
    )


TARGET = 0.5


def continuous_target() -> Probe:
    """One step, continuous 1-D action; reward -(a - 0.5)^2, best at the mean 0.5."""
    return Probe(
        1,
        lambda b: (jnp.zeros(b), _ones(b)),
        lambda s, a: Step(
            s,
            _ones(len(s)),
            -((a[:, 0] - TARGET) ** 2),
            jnp.ones(len(s), bool),
            jnp.zeros(len(s), bool),
            _ones(len(s)),
        ),
    )


def time_limit(truncate: bool) -> Probe:
    """Reward 1 every step, and every step ends the episode in the same state.

    Truncated (a time limit): V = 1 / (1 - gamma). Terminated: V = 1.
    """
    ones = lambda b: jnp.ones(b, bool)
    zeros = lambda b: jnp.zeros(b, bool)
    return Probe(
        1,
        lambda b: (jnp.zeros(b), _ones(b)),
        lambda s, a: Step(
            s,
            _ones(len(s)),
            jnp.ones(len(s)),
            zeros(len(s)) if truncate else ones(len(s)),
            ones(len(s)) if truncate else zeros(len(s)),
            _ones(len(s)),
        ),
    )


def make_collect(learner: ppo.Learner, probe: Probe, t: int):
    """A jitted T-step rollout: (train_state, env_state, obs, key) -> (batch, env_state, obs)."""

    @jax.jit
    def collect(ts, env_state, obs, key):
        def one(carry, k):
            env_state, obs = carry
            action, logp, value = learner.act(ts, obs, k)
            st = probe.step(env_state, action)
            next_value = learner.value(ts, st.real_next)
            row = ppo.Batch(
                obs, action, logp, value, st.reward, next_value, st.terminated, st.truncated
            )
            return (st.state, st.obs), row

        (env_state, obs), batch = jax.lax.scan(one, (env_state, obs), jax.random.split(key, t))
        return batch, env_state, obs

    return collect


def train(probe: Probe, config: ppo.PPOConfig, spec, *, updates=60, t=8, b=16, seed=0):
    """Trains PPO on a probe; returns (learner, final train state, last metrics)."""
    learner = ppo.make_learner(config, spec, num_updates=updates)
    key = jax.random.key(seed)
    key, k_init = jax.random.split(key)
    ts = learner.init(k_init, (probe.obs_dim,))
    env_state, obs = probe.reset(b)
    collect = make_collect(learner, probe, t)
    metrics = None
    for _ in range(updates):
        key, k_roll, k_upd = jax.random.split(key, 3)
        batch, env_state, obs = collect(ts, env_state, obs, k_roll)
        ts, metrics = learner.update(ts, batch, k_upd)
    return learner, ts, metrics
