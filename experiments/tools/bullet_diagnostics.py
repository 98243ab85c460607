"""Is each PyBullet task solvable as built, and how often does its sparse reward fire?

For loc and reach, over episodes on env seeds of their own (not training's, not the test's):

- **random**: uniform random actions: success rate, mean steps to success;
- **oracle**: a one-step lookahead that knows the state: at every step it tries each action
  from a saved physics state and keeps the one that brings the goal nearest (reach: finger-tip
  midpoint to cube; loc: camera target to cube), a lower bound on what a policy can do;
- **what the frames show**: the share of frames that show the moving part (loc: the cube;
  reach: the arm), i.e. differ from the scenery layer the renderer drew for the same camera.

Writes ``results/bullet_diagnostics.json``.

    python -m experiments.tools.bullet_diagnostics [--episodes 100] [--oracle-episodes 20]
"""

from __future__ import annotations

import argparse

import numpy as np
import pybullet as pb

from experiments.bench.common import write_result
from vrbfn_jax import envs

SEED_BASE = 10_000  # env seeds of this script only


def _moving_part_visible(env) -> bool:
    """Whether the frame shows the moving layer (loc: the cube; reach: the arm), i.e. differs
    from the scenery layer drawn for the same camera."""
    u = env.unwrapped
    return not np.array_equal(u._obs, u._layers[u._key][0])


def _distance(u) -> float:
    if hasattr(u, "_kuka"):
        return float(np.linalg.norm(u._effector() - u._cube_pos))
    return float(np.max(np.abs(u._target - u._cube_xy)))


def _oracle_action(env) -> int:
    """The action whose outcome is nearest the goal, tried from a saved physics state."""
    u = env.unwrapped
    saved = pb.saveState(physicsClientId=u._client)
    steps, ret = u._steps, u._return
    target = u._target.copy() if hasattr(u, "_target") else None
    q = u._q.copy() if hasattr(u, "_q") else None

    def restore():
        pb.restoreState(saved, physicsClientId=u._client)
        u._steps, u._return = steps, ret
        if target is not None:
            u._target = target.copy()
        if q is not None:
            u._q = q.copy()
            u._drive()

    best, best_d = 0, np.inf
    for a in range(u.action_space.n):
        restore()
        _, _, te, _, _ = u.step(a)
        d = -np.inf if te else _distance(u)
        if d < best_d:
            best, best_d = a, d
    restore()
    pb.removeState(saved, physicsClientId=u._client)
    return best


def _episodes(name: str, n: int, policy: str, rng) -> dict:
    env = envs.make(name)
    wins, lengths, shown, frames = [], [], 0, 0
    for ep in range(n):
        env.reset(seed=SEED_BASE + ep)
        while True:
            frames += 1
            shown += _moving_part_visible(env)
            a = _oracle_action(env) if policy == "oracle" else int(rng.integers(env.action_space.n))
            _, _, te, tr, info = env.step(a)
            if te or tr:
                wins.append(bool(te))
                lengths.append(info["episode"]["length"])
                break
    env.close()
    wins, lengths = np.array(wins), np.array(lengths)
    out = {
        "episodes": n,
        "success_rate": float(wins.mean()),
        "steps_to_success_mean": float(lengths[wins].mean()) if wins.any() else None,
        # loc: the cube; reach: the arm (the camera is locked on the cube, always in view).
        f"frames_with_{'arm' if name == 'reach' else 'cube'}": round(shown / frames, 3),
    }
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=100, help="random-action episodes per task")
    ap.add_argument("--oracle-episodes", type=int, default=20)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    figures = {}
    for name in ("loc", "reach"):
        figures[name] = {
            "random": _episodes(name, args.episodes, "random", rng),
            "oracle": _episodes(name, args.oracle_episodes, "oracle", rng),
        }
        for policy, f in figures[name].items():
            print(f"  {name:<6} {policy:<7} {f}")
    path = write_result(
        "bullet_diagnostics",
        figures,
        f"python -m experiments.tools.bullet_diagnostics --episodes {args.episodes} "
        f"--oracle-episodes {args.oracle_episodes}",
    )
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
