"""PPO on gymnasium's CartPole-v1 (state input, no extractor): a real learning check.

A plain host loop over a gymnasium vector env, the same shape as the training loop's:
jitted ``act`` per step, numpy buffers, one jitted ``update`` per rollout.

    python -m experiments.tools.cartpole [--steps 150000] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import ppo
from vrbfn_jax.networks import ActionSpec

# CartPole-v1 is "solved" at 195 in the gym leaderboard tradition (v0's threshold).
SOLVED = 195.0


def run(steps=150_000, seed=0, n_envs=8, t=128, lr=1e-3, window=20) -> dict:
    """Trains and returns {"curve": [(env_steps, mean of last `window` returns)], ...}."""
    envs = gym.make_vec(
        "CartPole-v1",
        num_envs=n_envs,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )
    num_updates = steps // (n_envs * t)
    learner = ppo.make_learner(ppo.PPOConfig(lr=lr), ActionSpec("discrete", 2), num_updates)
    key, k_init = jax.random.split(jax.random.key(seed))
    state = learner.init(k_init, (4,))
    obs, _ = envs.reset(seed=seed)
    ep_ret = np.zeros(n_envs)
    returns: list[float] = []
    curve = []
    t0 = time.perf_counter()
    for u in range(num_updates):
        rows = []
        for _ in range(t):
            key, k = jax.random.split(key)
            action, logp, value = learner.act(state, obs, k)
            action = np.asarray(action)
            next_obs, reward, term, trunc, info = envs.step(action)
            done = term | trunc
            real_next = next_obs.copy()
            if done.any():
                real_next[done] = np.stack(list(info["final_obs"][done]))
            next_value = learner.value(state, real_next)
            rows.append((obs, action, logp, value, reward, next_value, term, trunc))
            ep_ret += reward
            for i in np.flatnonzero(done):
                returns.append(float(ep_ret[i]))
                ep_ret[i] = 0.0
            obs = next_obs
        batch = ppo.Batch(*(jnp.asarray(np.stack(col)) for col in zip(*rows, strict=True)))
        key, k = jax.random.split(key)
        state, metrics = learner.update(state, batch, k)
        if float(metrics["nonfinite"]):
            raise FloatingPointError(f"non-finite loss at update {u}")
        curve.append(((u + 1) * n_envs * t, float(np.mean(returns[-window:])) if returns else 0.0))
    envs.close()
    solved_at = next((s for s, r in curve if r >= SOLVED), None)
    return {
        "curve": curve,
        "final_mean_return": curve[-1][1],
        "steps_to_195": solved_at,
        "wall_s": time.perf_counter() - t0,
        "episodes": len(returns),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = run(args.steps, args.seed)
    print(
        f"CartPole-v1: final mean return {out['final_mean_return']:.1f}, "
        f"first mean >= {SOLVED:.0f} at {out['steps_to_195']} steps, {out['wall_s']:.1f} s"
    )
    return out


if __name__ == "__main__":
    main()
