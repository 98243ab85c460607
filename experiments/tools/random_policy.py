"""Random-action returns over complete episodes (the paper's "Random action" row, Table 1).

Episodes run through the vector env with uniformly random actions; the first ``--episodes``
that finish are kept. Writes ``results/random_<env>.json``.

    python -m experiments.tools.random_policy --env hgs [--episodes 100] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import tempfile

import numpy as np

from experiments.bench.common import write_result
from vrbfn_jax.envs.vector import VectorEnv


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="hgs")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    os.chdir(tempfile.mkdtemp())
    stats = []
    rng = np.random.default_rng(args.seed)
    with VectorEnv(args.env, args.envs, num_workers=args.workers, seed=args.seed) as venv:
        venv.reset()
        n_act = venv.single_action_space.n
        while len(stats) < args.episodes:
            *_, info = venv.step(rng.integers(0, n_act, args.envs))
            stats += [ep for _, ep in info["episodes"]]
    stats = stats[: args.episodes]
    summary = {}
    for key in ("native_return", "return", "length"):
        vals = np.array([ep[key] for ep in stats], np.float64)
        summary[key] = {"mean": round(float(vals.mean()), 4), "std": round(float(vals.std()), 4)}
    figures = {"env": args.env, "episodes": len(stats), "seed": args.seed, **summary}
    cmd = f"python -m experiments.tools.random_policy --env {args.env} --episodes {args.episodes}"
    path = write_result(f"random_{args.env}", figures, cmd)
    n = summary["native_return"]
    print(
        f"{args.env}: random native return {n['mean']:.3f} +- {n['std']:.3f} over "
        f"{len(stats)} episodes; wrote {path}"
    )


if __name__ == "__main__":
    main()
