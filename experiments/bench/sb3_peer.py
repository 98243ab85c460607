"""Stable-Baselines3's PPO on our ViZDoom tasks: the SB3 side of ``make bench-peers``.

Two policies, on 8 ``SubprocVecEnv`` copies of our own env (so the same 64 x 64 frames, HUD,
frame skip, time limit and paper reward as our trainer), with our ``cnn`` method's PPO settings
(CleanRL's Atari values: 128 steps per env, 4 epochs, minibatches of 256, lr 2.5e-4 annealed
to 0, clip 0.2, entropy 0.01, value 0.5, gradient norm 0.5, advantages normalised):

- ``cnn_policy``: SB3's ``CnnPolicy`` (NatureCNN, 512 features, linear heads);
- ``our_cnn``: the paper's CNN (:class:`PaperCNN`, the layers of ``vrbfn_jax.cnn.Encoder``)
  as the features extractor, shared by an actor and a critic head of 128 tanh units each,
  as our ``cnn`` method. SB3 initialises it orthogonally (gain sqrt 2); ours is LeCun normal.

``train`` saves the model to ``--out``; ``eval`` runs our test episodes (``vrbfn_jax.evaluate``:
greedy, seeds ``SeedSequence([seed, 1])`` over 8 envs) with it. Each prints one JSON line.

    python -m experiments.bench.sb3_peer train --task hgs --policy our_cnn --steps 200000 --out M
    python -m experiments.bench.sb3_peer eval --task hgs --episodes 100 --out M
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
from torch import nn

from vrbfn_jax import cnn as paper_cnn

POLICIES = ("cnn_policy", "our_cnn")
SETTINGS = {
    "n_envs": 8,
    "n_steps": 128,
    "n_epochs": 4,
    "batch_size": 256,
    "lr": 2.5e-4,
    "anneal_lr": True,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
}


class PaperCNN(nn.Module):
    """``float32[N, 3, H, W]`` in [0, 1] -> ``float32[N, side * side * 64]``: the paper's CNN as
    ``vrbfn_jax.cnn.Encoder`` (ReLU after every layer), flattened in its (row, column, channel)
    order so that the same weights give the same features."""

    def __init__(self, in_channels: int = 3):
        super().__init__()
        layers, c = [], in_channels
        for out, k, s in zip(paper_cnn.CHANNELS, paper_cnn.KERNELS, paper_cnn.STRIDES, strict=True):
            layers += [nn.Conv2d(c, out, k, s), nn.ReLU()]
            c = out
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).permute(0, 2, 3, 1).flatten(1)


def load_flax(module: PaperCNN, params: dict) -> None:
    """Copies ``vrbfn_jax.cnn.Encoder``'s params (HWIO kernels) into ``module`` (OIHW)."""
    convs = [m for m in module.net if isinstance(m, nn.Conv2d)]
    for i, conv in enumerate(convs):
        p = params[f"Conv_{i}"]
        conv.weight.data = torch.from_numpy(np.array(p["kernel"])).permute(3, 2, 0, 1).clone()
        conv.bias.data = torch.from_numpy(np.array(p["bias"])).clone()


def _policy_kwargs(policy: str):
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    if policy == "cnn_policy":
        return "CnnPolicy", {}

    class Extractor(BaseFeaturesExtractor):
        def __init__(self, observation_space):
            side = paper_cnn.latent_side(observation_space.shape[1])
            super().__init__(observation_space, features_dim=side * side * paper_cnn.CHANNELS[-1])
            self.cnn = PaperCNN(observation_space.shape[0])

        def forward(self, obs):
            return self.cnn(obs)

    return "CnnPolicy", {
        "features_extractor_class": Extractor,
        "share_features_extractor": True,
        "net_arch": {"pi": [128], "vf": [128]},
        "activation_fn": nn.Tanh,
    }


def train(task: str, policy: str, steps: int, out: str, seed: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import SubprocVecEnv

    import vrbfn_jax.envs as envs

    torch.set_num_threads(2)
    s = SETTINGS
    venv = SubprocVecEnv([lambda: Monitor(envs.make(task)) for _ in range(s["n_envs"])])
    venv.seed(seed)
    name, kwargs = _policy_kwargs(policy)
    lr = s["lr"]
    model = PPO(
        name,
        venv,
        n_steps=s["n_steps"],
        n_epochs=s["n_epochs"],
        batch_size=s["batch_size"],
        learning_rate=(lambda progress: lr * progress) if s["anneal_lr"] else lr,
        gamma=s["gamma"],
        gae_lambda=s["gae_lambda"],
        clip_range=s["clip_range"],
        ent_coef=s["ent_coef"],
        vf_coef=s["vf_coef"],
        max_grad_norm=s["max_grad_norm"],
        policy_kwargs=kwargs,
        seed=seed,
        device="cpu",
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    train_s = time.perf_counter() - t0
    venv.close()
    model.save(out)
    params = sum(p.numel() for p in model.policy.parameters())
    return {"steps": int(model.num_timesteps), "train_s": round(train_s, 1), "params": params}


def evaluate(task: str, out: str, episodes: int, seed: int) -> dict:
    from stable_baselines3 import PPO

    from vrbfn_jax.evaluate import run_episodes

    torch.set_num_threads(2)
    model = PPO.load(out, device="cpu")

    def policy(frames, t):
        return model.predict(frames, deterministic=True)[0]

    eps = run_episodes(policy, task, seed, episodes, SETTINGS["n_envs"], 0, {})
    return {
        "returns": [float(e["native_return"]) for e in eps],
        "lengths": [int(e["length"]) for e in eps],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("command", choices=("train", "eval"))
    ap.add_argument("--task", choices=("dtc", "hgs"), required=True)
    ap.add_argument("--policy", choices=POLICIES, default="our_cnn")
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="the model's file (.zip)")
    args = ap.parse_args(argv)
    if args.steps <= 0 or args.episodes <= 0:
        ap.error("--steps and --episodes must be > 0")
    if args.command == "train":
        res = train(args.task, args.policy, args.steps, args.out, args.seed)
    else:
        res = evaluate(args.task, args.out, args.episodes, args.seed)
    print(json.dumps(res), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
