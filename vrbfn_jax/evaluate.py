"""Test episodes the paper's way: greedy actions (or sampled), on seeds never used in training.

Each env runs a fixed quota of episodes, so that short episodes are not over-counted (taking
the first k episodes to finish from N parallel envs would favour them).
"""

from __future__ import annotations

import numpy as np

from vrbfn_jax.envs.vector import VectorEnv

# Training env seeds derive from SeedSequence([seed, 0, update]); evaluation's from this branch.
EVAL_BRANCH = 1


def summarise(episodes: list[dict], with_success: bool) -> dict:
    """Mean and std of each episode statistic. ``with_success`` (the PyBullet tasks) adds the
    success rate and the outcome, +1 for a success and -1 for a failure: the paper's Table 2
    kuka cells (CNN exactly -1, Auto -0.98 +- 0.15) fit that figure and not the per-step sum,
    whose failed episode is 200 x -0.02 = -4."""
    out = {"episodes": len(episodes)}
    for key in ("native_return", "return", "length"):
        vals = np.array([ep[key] for ep in episodes], np.float64)
        out[key] = {
            "mean": float(vals.mean()) if len(vals) else float("nan"),
            "std": float(vals.std()) if len(vals) else float("nan"),
        }
    if with_success:
        wins = np.array([ep.get("success", False) for ep in episodes], bool)
        out["success_rate"] = float(wins.mean()) if len(wins) else float("nan")
        outcome = np.where(wins, 1.0, -1.0)
        out["outcome"] = {
            "mean": float(outcome.mean()) if len(wins) else float("nan"),
            "std": float(outcome.std()) if len(wins) else float("nan"),
        }
    return out


def run_episodes(
    policy,
    env: str,
    seed: int,
    episodes: int,
    num_envs: int,
    num_workers: int,
    env_kwargs,
    pin: bool = True,
) -> list[dict]:
    """Runs ``episodes`` complete episodes with ``policy(frames uint8[N,...], t) -> actions[N]``.

    Returns the episodes' stats, ordered by env then by episode.
    """
    num_envs = max(1, min(num_envs, episodes))
    if num_workers and num_envs % num_workers:
        num_workers = 0
    quota = [episodes // num_envs + (i < episodes % num_envs) for i in range(num_envs)]
    done: list[list[dict]] = [[] for _ in range(num_envs)]
    with VectorEnv(
        env, num_envs, num_workers, seed=[seed, EVAL_BRANCH], env_kwargs=env_kwargs, pin=pin
    ) as venv:
        obs = venv.reset()
        t = 0
        while any(len(d) < q for d, q in zip(done, quota, strict=True)):
            obs, _, _, _, info = venv.step(np.asarray(policy(obs, t)))
            t += 1
            for i, ep in info["episodes"]:
                if len(done[i]) < quota[i]:
                    done[i].append(ep)
    return [ep for d in done for ep in d]
