"""``make bench-peers``: our whole training command against Stable-Baselines3's PPO, side by side.

Both train on hgs for the same number of env steps from a fresh process, with no evaluation:

- ours: ``python -m experiments.train --env hgs --steps N --eval-episodes 0`` (VRBFN-PPO, the
  defaults of ``make exp``: 8 envs stepped in-process, acting here);
- ours with actors: the same with ``--actors 2`` (acting in 2 actor processes);
- ours with actors and tiles: that with ``--vrbfn.tile 8`` too (the tiled masks);
- SB3: ``PPO("CnnPolicy")`` (PyTorch on the CPU, NatureCNN) on 8 ``SubprocVecEnv`` copies of our
  own hgs env, so the same 64 x 64 frames (HUD drawn), frame skip and paper reward; CleanRL's
  Atari settings (128 steps per env, 4 epochs, minibatches of 256, lr 2.5e-4).

Each command's wall time is measured as a whole (imports, compilation, env start-up and
training), the two alternated ``--rounds`` times so that load from elsewhere falls on both;
the ratio is SB3's median over ours. Writes ``results/bench_peers.json``. SB3 and torch come
from the ``peers`` extra, which only ``make bench-peers`` installs (never CI).

    python -m experiments.bench.peers [--steps 200000] [--rounds 1]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.bench.common import write_result

ROOT = Path(__file__).resolve().parents[2]
SB3_SETTINGS = {"n_envs": 8, "n_steps": 128, "n_epochs": 4, "batch_size": 256, "lr": 2.5e-4}


def _sb3_main(steps: int, seed: int) -> None:
    """The SB3 side, run as its own process (``--sb3``)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import SubprocVecEnv

    import vrbfn_jax.envs as envs

    torch.set_num_threads(2)

    def make(i):
        # Monitor writes SB3's own episode record over ours (a different layout).
        return lambda: Monitor(envs.make("hgs"))

    s = SB3_SETTINGS
    venv = SubprocVecEnv([make(i) for i in range(s["n_envs"])])
    venv.seed(seed)
    model = PPO(
        "CnnPolicy",
        venv,
        n_steps=s["n_steps"],
        n_epochs=s["n_epochs"],
        batch_size=s["batch_size"],
        learning_rate=s["lr"],
        seed=seed,
        device="cpu",
        verbose=0,
    )
    model.learn(total_timesteps=steps)
    venv.close()


def _time(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def commands(steps: int, runs: str) -> dict[str, list[str]]:
    py = sys.executable
    return {
        "ours": [
            *(py, "-m", "experiments.train", "--env", "hgs", "--steps", str(steps)),
            *("--eval-episodes", "0", "--runs", runs, "--overwrite"),
        ],
        "ours_actors": [
            *(py, "-m", "experiments.train", "--env", "hgs", "--steps", str(steps)),
            *("--eval-episodes", "0", "--runs", runs, "--overwrite", "--actors", "2"),
        ],
        "ours_actors_tiled": [
            *(py, "-m", "experiments.train", "--env", "hgs", "--steps", str(steps)),
            *("--eval-episodes", "0", "--runs", runs, "--overwrite", "--actors", "2"),
            *("--vrbfn.tile", "8"),
        ],
        "sb3": [py, "-m", "experiments.bench.peers", "--sb3", "--steps", str(steps)],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--sb3", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.sb3:
        _sb3_main(args.steps, seed=0)
        return 0
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print(
            "error: SB3 is not installed; run `make bench-peers` (it installs it)", file=sys.stderr
        )
        return 2
    walls: dict[str, list[float]] = {k: [] for k in commands(args.steps, "")}
    with tempfile.TemporaryDirectory(prefix="bench_peers_") as runs:
        for r in range(args.rounds):
            for name, cmd in commands(args.steps, runs).items():
                walls[name].append(_time(cmd))
                print(f"round {r + 1}: {name} {walls[name][-1]:.1f} s", flush=True)
    med = {k: statistics.median(v) for k, v in walls.items()}
    figures = {
        "settings": {"env": "hgs", "steps": args.steps, "rounds": args.rounds, "sb3": SB3_SETTINGS},
        "command_wall_s": walls,
        "steps_per_s": {k: round(args.steps / v, 1) for k, v in med.items()},
        "ratio_sb3_to_ours": round(med["sb3"] / med["ours"], 2),
        "ratio_sb3_to_ours_actors": round(med["sb3"] / med["ours_actors"], 2),
        "ratio_sb3_to_ours_actors_tiled": round(med["sb3"] / med["ours_actors_tiled"], 2),
        "target_ratio": ">= 4",
    }
    cmd = f"python -m experiments.bench.peers --steps {args.steps} --rounds {args.rounds}"
    path = write_result("bench_peers", figures, cmd)
    print(json.dumps(figures, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
