"""Benchmark of the PPO learner: one ``update`` on a batch of the training loop's size.

Baseline, timed in the same run: forward and backward passes of both heads over the same
samples, ``epochs`` times, with no optimiser, shuffling or GAE (the bare FLOPs of an update).
Also runs the CartPole-v1 learning check. Writes ``results/bench_ppo.json``.

    python -m experiments.bench.ppo [--envs 8] [--steps 128] [--features 1002]
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import time_call, time_interleaved, write_result
from experiments.tools import cartpole
from vrbfn_jax import ppo
from vrbfn_jax.networks import ActionSpec


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--features", type=int, default=1002)
    ap.add_argument("--actions", type=int, default=4)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--skip-cartpole", action="store_true")
    args = ap.parse_args(argv)

    t, b, f = args.steps, args.envs, args.features
    cfg = ppo.PPOConfig()
    learner = ppo.make_learner(cfg, ActionSpec("discrete", args.actions), num_updates=1000)
    state = learner.init(jax.random.key(0), (f,))
    rng = np.random.default_rng(0)
    batch = ppo.Batch(
        obs=jnp.asarray(rng.random((t, b, f), dtype=np.float32)),
        actions=jnp.asarray(rng.integers(0, args.actions, (t, b)), jnp.int32),
        log_probs=jnp.full((t, b), -np.log(args.actions), jnp.float32),
        values=jnp.zeros((t, b), jnp.float32),
        rewards=jnp.asarray(rng.normal(size=(t, b)), jnp.float32),
        next_values=jnp.zeros((t, b), jnp.float32),
        terminated=jnp.zeros((t, b), bool),
        truncated=jnp.zeros((t, b), bool),
    )
    key = jax.random.key(1)
    actor, critic = learner.networks

    @jax.jit
    def bare(ap_, cp_, obs):
        def loss(p):
            return actor.apply(p[0], obs).sum() + critic.apply(p[1], obs).sum()

        g = (ap_, cp_)
        for _ in range(cfg.epochs):
            g = jax.grad(loss)(g)
        return g

    obs_flat = batch.obs.reshape(t * b, f)
    times = time_interleaved(
        {
            "update": lambda: learner.update(state, batch, key),
            "bare": lambda: bare(state.params.actor, state.params.critic, obs_flat),
        },
        reps=args.reps,
    )
    t_update, t_bare = times["update"], times["bare"]
    obs_act = batch.obs[0]
    t_act = time_call(lambda: learner.act(state, obs_act, key), reps=50)

    figures = {
        "settings": {
            "envs": b,
            "steps": t,
            "features": f,
            "epochs": cfg.epochs,
            "minibatches": cfg.num_minibatches,
        },
        "update_s": round(t_update, 5),
        "updates_per_s": round(1.0 / t_update, 2),
        "learner_env_steps_per_s": round(t * b / t_update, 1),
        "baseline_bare_fwd_bwd_s": round(t_bare, 5),
        "ratio_update_to_baseline": round(t_update / t_bare, 2),
        "act_ms_per_call": round(1e3 * t_act, 3),
    }
    print(f"PPO update: {t} steps x {b} envs, {f} features, {cfg.epochs}x{cfg.num_minibatches}")
    print(f"  update            {1e3 * t_update:8.2f} ms   ({figures['updates_per_s']} updates/s)")
    print(f"  learner-bound     {figures['learner_env_steps_per_s']:8.0f} env-steps/s")
    print(
        f"  bare fwd+bwd      {1e3 * t_bare:8.2f} ms   (update / bare = "
        f"{figures['ratio_update_to_baseline']})"
    )
    print(f"  act (B={b})        {figures['act_ms_per_call']:8.3f} ms per call")
    if not args.skip_cartpole:
        cp = cartpole.run(steps=150_000, seed=0)
        figures["cartpole"] = {
            "steps": 150_000,
            "seed": 0,
            "steps_to_mean_195": cp["steps_to_195"],
            "final_mean_return_last20": round(cp["final_mean_return"], 1),
            "wall_s": round(cp["wall_s"], 1),
            "episodes": cp["episodes"],
        }
        print(
            f"  CartPole-v1: mean >= 195 first at {cp['steps_to_195']} steps, final "
            f"{cp['final_mean_return']:.1f}, {cp['wall_s']:.1f} s for 150k steps"
        )
    path = write_result("bench_ppo", figures, "python -m experiments.bench.ppo")
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
