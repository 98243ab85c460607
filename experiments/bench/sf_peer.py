"""Sample Factory 2.1.1 on our ViZDoom tasks: the peer side of ``make bench-peers``.

Runs in Sample Factory's own venv (``.venv-sf``, built by ``make bench-peers``: it needs numpy < 2
and gymnasium < 1), so it imports nothing of ``vrbfn_jax``. Two subcommands, each printing one
JSON line on stdout last:

- ``train``: APPO with Sample Factory's own Doom model (its conv encoder, a GRU of 512, input
  and return normalisation) and its Doom defaults, on 2 rollout workers of 4 envs each, for
  ``--steps`` agent steps; it resumes from its own checkpoints in ``--train-dir``.
- ``eval``: ``--episodes`` greedy test episodes (``--eval_deterministic``, as its ``enjoy``) of
  the last checkpoint, one env, each episode reset with its own fixed seed.

The tasks follow ours (``vrbfn_jax.envs.doom``) where Sample Factory allows it: ViZDoom's own
scenario config with the HUD drawn, our buttons (no-op plus one button an action), frame skip
4, 160 x 120 rendered, resized to 64 x 64, the scenario's native reward with no shaping, 2100
tics. What still differs, and why, is in :data:`DIFFERENCES`.

    .venv-sf/bin/python experiments/bench/sf_peer.py train --task hgs --steps 200000 --train-dir D
    .venv-sf/bin/python experiments/bench/sf_peer.py eval --task hgs --episodes 100 --train-dir D
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import shutil
import sys
import time

TASKS = {
    "dtc": ("defend_the_center", ("TURN_LEFT", "TURN_RIGHT", "ATTACK")),
    "hgs": ("health_gathering_supreme", ("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD")),
}
FRAME_SKIP = 4
WORKERS, ENVS_PER_WORKER = 2, 4  # 8 envs, as our trainer, on the machine's 2 cores
EVAL_SEED_BASE = 1_000_000  # episode e of the test is reset with seed EVAL_SEED_BASE + e
# Sample Factory 2.1.1 calls torch.load without weights_only, and torch >= 2.6 then refuses its
# checkpoints once they hold a numpy scalar (its best reward, after the first real episodes):
# load_checkpoint logs the refusal and returns None, so a resume silently starts from scratch and
# the test finds no model. The checkpoints are the peer's own files, written by this bench.
os.environ.setdefault("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")

DIFFERENCES = {
    "model": "its Doom model (conv encoder, GRU of 512, input and return normalisation), not "
    "ours: the peer as its users run it",
    "algorithm": "APPO (asynchronous, V-trace off by default in 2.1.1, 1 epoch of minibatches "
    "of 1024 over rollouts of 32) with its Doom defaults, not our PPO settings",
    "training_reward": "the scenario's native reward (dtc: +1 a kill, -1 at death; hgs: +1 a "
    "tic alive, -100 at death); ours trains on the paper's reward and scores the native one",
    "resize": "cv2 nearest-neighbour (its ResizeWrapper), ours bilinear",
    "time_limit": "the engine's episode_timeout of 2100 tics ends the episode as terminated; "
    "ours truncates at 525 steps (the same tics) and bootstraps",
    "engine": "vizdoom 1.2.4 (its venv), ours 1.3.2: the same seed gives other episodes",
    "test_seeds": f"one env, episode e reset with seed {EVAL_SEED_BASE} + e; ours: "
    "SeedSequence([seed, 1]) over 8 envs",
}


def write_config(task: str, train_dir: str) -> str:
    """ViZDoom's own scenario config for ``task``, rewritten with the HUD on and our buttons,
    the wad copied beside it; returns the new file's path (Sample Factory takes absolute paths)."""
    import vizdoom

    scenario, buttons = TASKS[task]
    src = os.path.join(vizdoom.scenarios_path, f"{scenario}.cfg")
    with open(src) as f:
        text = f.read()
    # ViZDoom reads the wad's path relative to the config's folder, so the wad goes beside it.
    os.makedirs(train_dir, exist_ok=True)
    shutil.copyfile(
        os.path.join(vizdoom.scenarios_path, f"{scenario}.wad"),
        os.path.join(train_dir, f"{scenario}.wad"),
    )
    text = re.sub(
        r"(?m)^\s*doom_scenario_path\s*=.*$", f"doom_scenario_path = {scenario}.wad", text
    )
    text = re.sub(r"(?m)^\s*render_hud\s*=.*$", "render_hud = true", text)
    text = re.sub(
        r"(?ms)^\s*available_buttons\s*=\s*\{.*?\}",
        "available_buttons = { " + " ".join(buttons) + " }",
        text,
    )
    out = os.path.join(train_dir, f"vrbfn_{task}.cfg")
    with open(out, "w") as f:
        f.write(text)
    return out


def register(task: str, train_dir: str) -> str:
    """Registers ``vrbfn_<task>`` with Sample Factory and its Doom model; returns the env name."""
    from gymnasium.spaces import Discrete
    from sample_factory.algo.utils.context import global_model_factory
    from sample_factory.envs.env_utils import register_env
    from sf_examples.vizdoom.doom.doom_model import make_vizdoom_encoder
    from sf_examples.vizdoom.doom.doom_utils import DoomSpec, make_doom_env_from_spec

    name = f"vrbfn_{task}"
    n_buttons = len(TASKS[task][1])
    spec = DoomSpec(name, write_config(task, train_dir), Discrete(1 + n_buttons), 1.0)
    register_env(name, functools.partial(make_doom_env_from_spec, spec))
    global_model_factory().register_encoder_factory(make_vizdoom_encoder)
    return name


def sf_argv(task: str, steps: int, train_dir: str, seed: int) -> list[str]:
    """Sample Factory's command line for a run of ``steps`` agent steps (its env steps count
    frames, frame skip included)."""
    return [
        f"--env=vrbfn_{task}",
        f"--experiment={task}",
        f"--train_dir={train_dir}",
        "--algo=APPO",
        "--device=cpu",
        f"--num_workers={WORKERS}",
        f"--num_envs_per_worker={ENVS_PER_WORKER}",
        "--with_wandb=False",
        "--res_w=64",
        "--res_h=64",
        "--wide_aspect_ratio=False",
        f"--env_frameskip={FRAME_SKIP}",
        f"--train_for_env_steps={steps * FRAME_SKIP}",
        f"--seed={seed}",
        "--restart_behavior=resume",
        "--save_every_sec=120",
        "--keep_checkpoints=2",
    ]


def parse(argv: list[str], evaluation: bool = False):
    from sf_examples.vizdoom.train_vizdoom import parse_vizdoom_cfg

    return parse_vizdoom_cfg(argv=argv, evaluation=evaluation)


def train(task: str, steps: int, train_dir: str, seed: int) -> dict:
    from sample_factory.train import run_rl

    register(task, train_dir)
    cfg = parse(sf_argv(task, steps, train_dir, seed))
    t0 = time.perf_counter()
    status = run_rl(cfg)
    train_s = time.perf_counter() - t0
    if int(status) != 0:
        raise SystemExit(f"error: Sample Factory stopped with status {int(status)}")
    return {"steps": trained_steps(train_dir, task), "train_s": round(train_s, 1)}


def trained_steps(train_dir: str, task: str) -> int:
    """Agent steps of the last checkpoint, from its name ``checkpoint_<updates>_<frames>.pth``
    (Sample Factory counts frames, frame skip included)."""
    folder = os.path.join(train_dir, task, "checkpoint_p0")
    names = [n for n in os.listdir(folder) if n.startswith("checkpoint_") and n.endswith(".pth")]
    if not names:
        raise SystemExit(f"error: no checkpoint in {folder}")
    frames = max(int(n.removesuffix(".pth").rsplit("_", 1)[1]) for n in names)
    return frames // FRAME_SKIP


def evaluate(task: str, episodes: int, train_dir: str, seed: int) -> dict:
    """Greedy episodes of the last checkpoint: ``{"returns": [...], "lengths": [...]}``."""
    import torch
    from sample_factory.algo.learning.learner import Learner
    from sample_factory.algo.utils.action_distributions import argmax_actions
    from sample_factory.algo.utils.make_env import make_env_func_batched
    from sample_factory.algo.utils.rl_utils import prepare_and_normalize_obs
    from sample_factory.cfg.arguments import load_from_checkpoint
    from sample_factory.model.actor_critic import create_actor_critic
    from sample_factory.model.model_utils import get_rnn_size
    from sample_factory.utils.attr_dict import AttrDict

    register(task, train_dir)
    argv = sf_argv(task, 1, train_dir, seed) + [
        "--no_render",
        "--eval_deterministic=True",
        f"--eval_env_frameskip={FRAME_SKIP}",
    ]
    cfg = load_from_checkpoint(parse(argv, evaluation=True))
    cfg.num_envs = 1
    env = make_env_func_batched(cfg, env_config=AttrDict(worker_index=0, vector_index=0, env_id=0))
    model = create_actor_critic(cfg, env.observation_space, env.action_space)
    model.eval()
    model.model_to_device(torch.device("cpu"))
    checkpoints = Learner.get_checkpoints(Learner.checkpoint_dir(cfg, 0), "checkpoint_*")
    model.load_state_dict(Learner.load_checkpoint(checkpoints, torch.device("cpu"))["model"])
    returns, lengths = [], []
    with torch.no_grad():
        for e in range(episodes):
            obs, _ = env.reset(seed=EVAL_SEED_BASE + e)
            rnn = torch.zeros([1, get_rnn_size(cfg)], dtype=torch.float32)
            total, length, done = 0.0, 0, False
            while not done:
                out = model(prepare_and_normalize_obs(model, obs), rnn)
                rnn = out["new_rnn_states"]
                action = argmax_actions(model.action_distribution())
                obs, rew, term, trunc, _ = env.step(action.reshape(1, 1).numpy())
                total += float(rew[0])
                length += 1
                done = bool(term[0]) or bool(trunc[0])
            returns.append(total)
            lengths.append(length)
    env.close()
    return {"returns": returns, "lengths": lengths}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("command", choices=("train", "eval"))
    ap.add_argument("--task", choices=sorted(TASKS), required=True)
    ap.add_argument("--train-dir", required=True)
    ap.add_argument("--steps", type=int, default=200_000, help="agent steps to train for")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.steps <= 0 or args.episodes <= 0:
        ap.error("--steps and --episodes must be > 0")
    if args.command == "train":
        out = train(args.task, args.steps, args.train_dir, args.seed)
    else:
        out = evaluate(args.task, args.episodes, args.train_dir, args.seed)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
