"""A JAX-native PPO agent on gymnax's MinAtar that imports ``vrbfn_jax.extract``: environment
steps, rendering, extraction, GAE and the epochs compiled as one program.

Written as an agent author would write it, in PureJaxRL's layout: its own PPO in this file,
the environment from gymnax, and from vrbfn_jax the extractor (and, for the CNN row, the
paper's encoder, ``vrbfn_jax.cnn.Encoder``). It runs in a venv of its own, built by ``make
native-venv`` from the core wheel, gymnax 1.0.1 and six (gymnax wants gymnasium < 1.4 and
imports six without declaring it), never in ``.venv``::

    make native GAME=breakout ENCODER=vrbfn SEED=0 NSEEDS=3 STEPS=250000
    .venv-native/bin/python experiments/jax_native.py --game breakout --encoder cnn --seeds 3
    .venv-native/bin/python experiments/jax_native.py --bench     # compiled against host-stepped

Data flow, one update (for every seed at once, under ``jax.vmap``): MinAtar's symbolic
observation ``bool[E, 10, 10, C]`` -> :func:`render` (``uint8[E, 64, 64, 3]``, one named colour
a channel) -> the encoder's input (VRBFN features ``float32[E, 1002]``, the frames for the CNN,
or the flattened symbols) -> :class:`ActorCritic` -> an action, ``T`` steps under ``lax.scan``
-> :func:`gae` -> ``epochs x minibatches`` steps of :func:`ppo_loss`. ``chunk`` updates make one
jitted call; a checkpoint follows each, so a stopped run resumes where its last one left it.

Settings are gymnax-blines' MinAtar PPO (64 envs x 128 steps, 4 epochs of 8 minibatches, Adam
5e-4 after a 5 % warmup, gamma 0.999, lambda 0.95, clip 0.2, entropy 0.01, value 0.5, gradient
norm 0.5, separate actor and critic MLPs of 2 x 256) for every encoder. Test episodes are
sampled from the policy, as gymnax's published returns are.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import flax.linen as nn
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from vrbfn_jax import cnn, extract, record

ROOT = Path(__file__).resolve().parents[1]
SIZE = 64  # the paper's frame side

# Each game's object channels in MinAtar's order, each with the colour it is drawn in.
GAMES = {
    "breakout": (
        "Breakout-MinAtar",
        (("paddle", "white"), ("ball", "yellow"), ("trail", "orange"), ("brick", "red")),
    ),
    "space_invaders": (
        "SpaceInvaders-MinAtar",
        (
            ("cannon", "green"),
            ("alien", "grey"),
            ("alien_left", "magenta"),
            ("alien_right", "cyan"),
            ("friendly_bullet", "yellow"),
            ("enemy_bullet", "red"),
        ),
    ),
    "asterix": (
        "Asterix-MinAtar",
        (("player", "green"), ("enemy", "red"), ("trail", "orange"), ("gold", "yellow")),
    ),
    "freeway": (
        "Freeway-MinAtar",
        (
            ("chicken", "yellow"),
            ("car", "red"),
            ("speed1", "blue"),
            ("speed2", "cyan"),
            ("speed3", "green"),
            ("speed4", "orange"),
            ("speed5", "magenta"),
        ),
    ),
}
RGB = {
    "white": (255, 255, 255),
    "yellow": (255, 221, 0),
    "orange": (255, 140, 0),
    "red": (220, 40, 40),
    "green": (50, 205, 50),
    "grey": (150, 150, 150),
    "magenta": (220, 0, 220),
    "cyan": (0, 205, 210),
    "blue": (60, 100, 230),
}
ENCODERS = ("vrbfn", "cnn", "symbolic")
# gymnax's published PPO returns on MinAtar (10M steps, the 256 x 2 MLP on the symbols).
GYMNAX_PUBLISHED = {"asterix": 15, "breakout": 28, "freeway": 58, "space_invaders": 131}


class SettingsError(ValueError):
    """A bad setting or a run directory that holds another run: one line for the user."""


@dataclasses.dataclass(frozen=True)
class Config:
    """One run: a game, an encoder and ``seeds`` seeds trained together under ``jax.vmap``."""

    game: str = "breakout"
    """breakout, space_invaders, asterix or freeway."""
    encoder: str = "vrbfn"
    """vrbfn (fixed VRBFN features of the rendered frame), cnn (the paper's CNN on the frame,
    trained end to end) or symbolic (MinAtar's own 10 x 10 x C observation, flattened)."""
    seed: int = 0
    """The first seed; the run trains seed, seed + 1, ..., seed + seeds - 1."""
    seeds: int = 3
    steps: int = 250_000
    """Environment steps per seed (rounded down to whole updates)."""
    num_envs: int = 64
    rollout: int = 128
    epochs: int = 4
    minibatches: int = 8
    lr: float = 5e-4
    warmup: float = 0.05
    """Share of the optimiser steps over which the learning rate rises from 0 to ``lr``."""
    gamma: float = 0.999
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 256
    num_fields: int = 334
    """VRBFN's receptive fields (334 x 3 colour RBFs = the paper's 1002 features)."""
    chunk: int = 25
    """Updates per jitted call; a checkpoint is written after each."""
    test_episodes: int = 64
    """Test episodes per seed after training, sampled actions, on keys training never uses."""
    out: str = "runs/native"

    @property
    def num_updates(self) -> int:
        return self.steps // (self.num_envs * self.rollout)

    @property
    def path(self) -> Path:
        return Path(self.out) / self.game / self.encoder / f"seeds{self.seed}-{self.last_seed}"

    @property
    def last_seed(self) -> int:
        return self.seed + self.seeds - 1


def check(cfg: Config) -> Config:
    """``cfg`` if it is valid, else SettingsError with one line that says what is allowed."""
    if cfg.game not in GAMES:
        raise SettingsError(f"unknown game {cfg.game!r}; allowed: {', '.join(GAMES)}")
    if cfg.encoder not in ENCODERS:
        raise SettingsError(f"unknown encoder {cfg.encoder!r}; allowed: {', '.join(ENCODERS)}")
    for name in ("seeds", "num_envs", "rollout", "epochs", "minibatches", "chunk", "hidden"):
        if getattr(cfg, name) < 1:
            raise SettingsError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.seed < 0 or cfg.test_episodes < 1 or cfg.num_fields < 1:
        raise SettingsError("seed must be >= 0, test_episodes and num_fields >= 1")
    if cfg.num_updates < 1:
        raise SettingsError(
            f"steps={cfg.steps} is less than one update of num_envs x rollout = "
            f"{cfg.num_envs * cfg.rollout} steps"
        )
    if (cfg.num_envs * cfg.rollout) % cfg.minibatches:
        raise SettingsError(
            f"num_envs x rollout = {cfg.num_envs * cfg.rollout} does not split into "
            f"{cfg.minibatches} minibatches"
        )
    return cfg


# ---------------------------------------------------------------------------------------------
# Frames and the encoders' inputs


def palette(game: str) -> jax.Array:
    """``uint8[C + 1, 3]``: black for an empty cell, then each channel's colour."""
    return jnp.asarray([(0, 0, 0), *(RGB[colour] for _, colour in GAMES[game][1])], jnp.uint8)


def render(obs: jax.Array, colours: jax.Array) -> jax.Array:
    """MinAtar's ``[..., h, w, C]`` (0/1) -> ``uint8[..., 64, 64, 3]``, nearest-neighbour cells.

    Each pixel takes its cell's colour: that of the last channel set there (MinAtar's later
    channels are the ones that tell apart what an earlier one holds: the alien's direction, a
    car's speed), black where none is."""
    h, w, c = obs.shape[-3:]
    rows = (jnp.arange(SIZE) * h) // SIZE
    cols = (jnp.arange(SIZE) * w) // SIZE
    cells = obs[..., rows, :, :][..., :, cols, :]  # [..., 64, 64, C]
    top = jnp.max(jnp.where(cells > 0, jnp.arange(1, c + 1), 0), axis=-1)
    return colours[top]


class Fixed(NamedTuple):
    """What the encoder holds fixed, per seed: VRBFN's fields and masks (empty otherwise)."""

    fields: extract.RBFParams | tuple = ()
    masks: jax.Array | tuple = ()


def fixed_for(cfg: Config, key: jax.Array) -> Fixed:
    """The encoder's fixed part, drawn from ``key``: ``masks`` float32[N, 64 * 64]."""
    if cfg.encoder != "vrbfn":
        return Fixed()
    fields = extract.init(key, num_fields=cfg.num_fields, channels=3)
    return Fixed(fields, extract.masks(fields, SIZE, SIZE))


def observe(cfg: Config, fixed: Fixed, obs: jax.Array) -> jax.Array:
    """``float32[E, 10, 10, C]`` -> the network's input: ``float32[E, 3N]`` (vrbfn),
    ``uint8[E, 64, 64, 3]`` (cnn) or ``float32[E, 100 C]`` (symbolic)."""
    if cfg.encoder == "symbolic":
        return obs.reshape(*obs.shape[:-3], -1)
    frames = render(obs, palette(cfg.game))
    if cfg.encoder == "cnn":
        return frames
    return extract.extract(fixed.fields, fixed.masks, frames)


# ---------------------------------------------------------------------------------------------
# The network


class MLP(nn.Module):
    """``[..., F] -> [..., out]``: two ReLU layers of ``hidden``, orthogonal init."""

    out: int
    hidden: int
    scale: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden, kernel_init=nn.initializers.orthogonal(2**0.5))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.scale))(x)


class ActorCritic(nn.Module):
    """The encoder's input ``[E, ...]`` -> (logits ``[E, A]``, value ``[E]``); separate actor
    and critic MLPs, on the CNN's latent when ``conv`` (the CNN shared by both)."""

    num_actions: int
    hidden: int
    conv: bool

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        if self.conv:
            x = cnn.Encoder()(x)
        logits = MLP(self.num_actions, self.hidden, 0.01)(x)
        value = MLP(1, self.hidden, 1.0)(x)[..., 0]
        return logits, value


# ---------------------------------------------------------------------------------------------
# PPO


class Transition(NamedTuple):
    """One step of every env: ``x`` the network's input ``[E, ...]``, the rest ``[E]``;
    ``finished`` the return of an episode that ended at this step (else 0)."""

    x: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    finished: jax.Array


class Runner(NamedTuple):
    """Everything a seed's training carries from one update to the next (the checkpoint)."""

    params: dict
    opt_state: optax.OptState
    env_state: object
    obs: jax.Array
    episode_return: jax.Array
    key: jax.Array
    fixed: Fixed
    update: jax.Array


def gae(traj: Transition, last_value: jax.Array, gamma: float, lam: float):
    """Generalised advantage estimation over ``[T, E]``: ``(advantages, value targets)``."""

    def step(carry, t):
        advantage, next_value = carry
        not_done = 1.0 - t.done
        delta = t.reward + gamma * next_value * not_done - t.value
        advantage = delta + gamma * lam * not_done * advantage
        return (advantage, t.value), advantage

    _, adv = jax.lax.scan(step, (jnp.zeros_like(last_value), last_value), traj, reverse=True)
    return adv, adv + traj.value


def ppo_loss(params, net: ActorCritic, mb: Transition, adv, targets, cfg: Config):
    """The clipped PPO objective on one minibatch ``[M, ...]``: ``(loss, (pg, value, entropy))``."""
    logits, value = net.apply(params, mb.x)
    log_probs = jax.nn.log_softmax(logits)
    log_prob = jnp.take_along_axis(log_probs, mb.action[..., None], axis=-1)[..., 0]
    ratio = jnp.exp(log_prob - mb.log_prob)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv).mean()
    v_clipped = mb.value + jnp.clip(value - mb.value, -cfg.clip, cfg.clip)
    v_loss = 0.5 * jnp.maximum((value - targets) ** 2, (v_clipped - targets) ** 2).mean()
    entropy = -(jnp.exp(log_probs) * log_probs).sum(-1).mean()
    return pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy, (pg, v_loss, entropy)


METRICS = ("return", "episodes", "loss_pg", "loss_value", "entropy")


class Agent(NamedTuple):
    """A run's pure functions, each for one seed (``jax.vmap`` them for several)."""

    init: Callable  # key -> Runner
    env_step: Callable  # (Runner, None) -> (Runner, Transition): one step of every env
    learn: Callable  # (Runner, Transition[T, E]) -> (Runner, metrics): GAE, then the epochs
    update: Callable  # Runner -> (Runner, metrics): T env steps under lax.scan, then learn
    evaluate: Callable  # (Runner, key) -> float32[test_episodes], sampled actions


def make_agent(cfg: Config) -> Agent:
    env, env_params = gymnax.make(GAMES[cfg.game][0])
    net = ActorCritic(env.num_actions, cfg.hidden, cfg.encoder == "cnn")
    batch = cfg.num_envs * cfg.rollout
    opt_steps = cfg.num_updates * cfg.epochs * cfg.minibatches
    schedule = optax.linear_schedule(0.0, cfg.lr, max(1, int(cfg.warmup * opt_steps)))
    tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(schedule, eps=1e-5))
    reset = jax.vmap(env.reset, in_axes=(0, None))
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None))

    def init(key):
        k_fixed, k_params, k_env, key = jax.random.split(key, 4)
        fixed = fixed_for(cfg, k_fixed)
        obs, env_state = reset(jax.random.split(k_env, cfg.num_envs), env_params)
        params = net.init(k_params, observe(cfg, fixed, obs))
        zeros = jnp.zeros(cfg.num_envs)
        return Runner(params, tx.init(params), env_state, obs, zeros, key, fixed, jnp.int32(0))

    def env_step(r: Runner, _):
        key, k_act, k_env = jax.random.split(r.key, 3)
        x = observe(cfg, r.fixed, r.obs)
        logits, value = net.apply(r.params, x)
        action = jax.random.categorical(k_act, logits)
        log_prob = jnp.take_along_axis(jax.nn.log_softmax(logits), action[:, None], 1)[:, 0]
        obs, env_state, reward, terminated, truncated, _ = step(
            jax.random.split(k_env, cfg.num_envs), r.env_state, action, env_params
        )
        # An episode's end, by the game or its time limit, as PureJaxRL reads it (gymnax has
        # already reset the env: ``obs`` is the next episode's first).
        done = (terminated | truncated).astype(jnp.float32)
        ret = r.episode_return + reward
        t = Transition(x, action, log_prob, value, reward, done, ret * done)
        return r._replace(env_state=env_state, obs=obs, episode_return=ret * (1 - done), key=key), t

    def learn(r: Runner, traj: Transition):
        _, last_value = net.apply(r.params, observe(cfg, r.fixed, r.obs))
        adv, targets = gae(traj, last_value, cfg.gamma, cfg.gae_lambda)
        grad_fn = jax.value_and_grad(ppo_loss, has_aux=True)

        def minibatch(carry, mb):
            params, opt_state = carry
            (_, aux), grads = grad_fn(params, net, *mb, cfg)
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), aux

        def epoch(carry, key):
            order = jax.random.permutation(key, batch)
            shuffle = lambda a: a.reshape(batch, *a.shape[2:])[order].reshape(
                cfg.minibatches, batch // cfg.minibatches, *a.shape[2:]
            )
            data = jax.tree.map(shuffle, (traj, adv, targets))
            return jax.lax.scan(minibatch, carry, data)

        key, k_epochs = jax.random.split(r.key)
        (params, opt_state), aux = jax.lax.scan(
            epoch, (r.params, r.opt_state), jax.random.split(k_epochs, cfg.epochs)
        )
        episodes = traj.done.sum()
        metrics = {
            "return": traj.finished.sum() / jnp.maximum(episodes, 1.0),
            "episodes": episodes,
            **{name: a.mean() for name, a in zip(METRICS[2:], aux, strict=True)},
        }
        r = r._replace(params=params, opt_state=opt_state, key=key, update=r.update + 1)
        return r, metrics

    def update(r: Runner):
        r, traj = jax.lax.scan(env_step, r, None, cfg.rollout)
        return learn(r, traj)

    def evaluate(r: Runner, key):
        k_reset, key = jax.random.split(key)
        obs, state = reset(jax.random.split(k_reset, cfg.test_episodes), env_params)

        def play(carry, key):
            obs, state, total, alive = carry
            k_act, k_env = jax.random.split(key)
            logits, _ = net.apply(r.params, observe(cfg, r.fixed, obs))
            action = jax.random.categorical(k_act, logits)
            keys = jax.random.split(k_env, cfg.test_episodes)
            obs, state, reward, terminated, truncated, _ = step(keys, state, action, env_params)
            done = (terminated | truncated).astype(jnp.float32)
            return (obs, state, total + reward * alive, alive * (1 - done)), None

        start = (obs, state, jnp.zeros(cfg.test_episodes), jnp.ones(cfg.test_episodes))
        # gymnax ends every episode at max_steps_in_episode, so this many steps finish them all.
        steps = jax.random.split(key, env_params.max_steps_in_episode)
        (_, _, total, _), _ = jax.lax.scan(play, start, steps)
        return total

    return Agent(init, env_step, learn, update, evaluate)


def seed_keys(cfg: Config, stream: int = 0) -> jax.Array:
    """One key per seed: stream 0 trains, stream 1 draws the test episodes."""
    return jnp.stack(
        [
            jax.random.fold_in(jax.random.PRNGKey(s), stream)
            for s in range(cfg.seed, cfg.last_seed + 1)
        ]
    )


def init_seeds(agent: Agent, keys: jax.Array) -> Runner:
    """Every seed's Runner, stacked: ``Runner[S]``. Each is drawn by its own jitted call (under
    ``jax.vmap``, the batched QR of the orthogonal init hangs XLA's CPU runtime at 1002 inputs)."""
    init = jax.jit(agent.init)
    return jax.tree.map(lambda *xs: jnp.stack(xs), *[init(k) for k in keys])


def compiled_chunk(agent: Agent, length: int) -> Callable:
    """``length`` updates of every seed as one jitted call:
    ``Runner[S] -> (Runner[S], metrics[S, length])``."""

    def run(r: Runner):
        return jax.lax.scan(lambda r, _: agent.update(r), r, None, length)

    return jax.jit(jax.vmap(run))


# ---------------------------------------------------------------------------------------------
# The host loop: chunks, checkpoints, the record


def _save(path: Path, runner: Runner, rows: list[dict], cfg: Config) -> None:
    leaves = [np.asarray(x) for x in jax.tree.leaves(runner)]
    buf = io.BytesIO()
    np.savez(buf, *leaves)
    record.write_text(path / "checkpoint.npz", buf.getvalue())
    meta = {"config": dataclasses.asdict(cfg), "updates": int(runner.update[0]), "rows": rows}
    record.write_text(path / "checkpoint.json", json.dumps(meta))


def _resume(path: Path, template: Runner, cfg: Config) -> tuple[Runner, list[dict]] | None:
    if not (path / "checkpoint.json").exists():
        return None
    meta = json.loads((path / "checkpoint.json").read_text())
    mine = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "out"}
    theirs = {k: v for k, v in meta["config"].items() if k != "out"}
    if mine != theirs:
        diff = sorted(k for k in mine if mine[k] != theirs.get(k))
        raise SettingsError(
            f"{path} holds a run of other settings ({', '.join(diff)}); use another --out"
        )
    with np.load(path / "checkpoint.npz") as f:
        leaves = [f[f"arr_{i}"] for i in range(len(f.files))]
    treedef = jax.tree.structure(template)
    if len(leaves) != treedef.num_leaves:
        raise SettingsError(f"{path}/checkpoint.npz does not match this code's runner; remove it")
    return jax.tree.unflatten(treedef, [jnp.asarray(x) for x in leaves]), meta["rows"]


def _write_rows(path: Path, rows: list[dict]) -> None:
    out = io.StringIO()
    w = csv.DictWriter(out, fieldnames=["seed", "update", "env_steps", *METRICS])
    w.writeheader()
    w.writerows(rows)
    record.write_text(path / "metrics.csv", out.getvalue())


def _plot(path: Path, rows: list[dict], cfg: Config) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for s in range(cfg.seed, cfg.last_seed + 1):
        mine = [r for r in rows if r["seed"] == s and r["episodes"] > 0]
        ax.plot([r["env_steps"] for r in mine], [r["return"] for r in mine], label=f"seed {s}")
    ax.set(
        xlabel="env steps (per seed)", ylabel="training return", title=f"{cfg.game}, {cfg.encoder}"
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path / "curve.png", dpi=110)
    plt.close(fig)


def rows_of(cfg: Config, metrics: dict, done: int, k: int) -> list[dict]:
    """metrics.csv's rows of a chunk's ``metrics`` (each ``[S, k]``), updates done + 1 on."""
    rows = []
    for s in range(cfg.seeds):
        for j in range(k):
            row = {"seed": cfg.seed + s, "update": done + j + 1}
            row["env_steps"] = row["update"] * cfg.num_envs * cfg.rollout
            rows.append(row | {m: float(metrics[m][s, j]) for m in METRICS})
    return rows


def _log(line: str) -> None:
    print(line, flush=True)  # a line at a time, also into a log file


def train(cfg: Config, log: Callable = _log) -> dict:
    """Trains every seed of ``cfg`` to ``cfg.steps`` (resuming a checkpoint), tests each, and
    writes ``result.json`` (with its record), ``metrics.csv`` and ``curve.png``; the last
    ``checkpoint.npz`` stays, the trained agent."""
    check(cfg)
    stamp = record.begin(root=ROOT)
    path = cfg.path
    if (path / "result.json").exists():
        log(f"already done: {path / 'result.json'}")
        return json.loads((path / "result.json").read_text())
    path.mkdir(parents=True, exist_ok=True)
    agent = make_agent(cfg)
    runner = init_seeds(agent, seed_keys(cfg))
    resumed = _resume(path, runner, cfg)
    runner, rows = resumed if resumed else (runner, [])
    done = int(runner.update[0])
    if done:
        log(f"resumed at update {done}/{cfg.num_updates} from {path / 'checkpoint.npz'}")
    chunks = {}
    t0, steps_done = time.perf_counter(), 0
    per_update = cfg.num_envs * cfg.rollout
    while done < cfg.num_updates:
        k = min(cfg.chunk, cfg.num_updates - done)
        run = chunks.setdefault(k, compiled_chunk(agent, k))
        runner, metrics = run(runner)
        rows += rows_of(cfg, jax.device_get(metrics), done, k)
        done += k
        steps_done += k * per_update * cfg.seeds
        _save(path, runner, rows, cfg)
        _write_rows(path, rows)
        last = [r["return"] for r in rows[-cfg.seeds * k :] if r["episodes"] > 0]
        rate = steps_done / (time.perf_counter() - t0)
        log(
            f"update {done}/{cfg.num_updates}  steps {done * per_update:,} per seed  "
            f"return {np.mean(last) if last else float('nan'):.2f}  {rate:,.0f} env-steps/s"
        )
    test = jax.jit(jax.vmap(agent.evaluate))(runner, seed_keys(cfg, stream=1))
    test = np.asarray(test)
    result = {
        "config": dataclasses.asdict(cfg),
        "env_steps_per_seed": cfg.num_updates * per_update,
        "test": {
            "episodes_per_seed": cfg.test_episodes,
            "policy": "sampled",
            "per_seed": {
                str(cfg.seed + s): {"mean": float(test[s].mean()), "std": float(test[s].std())}
                for s in range(cfg.seeds)
            },
        },
        "gymnax_published": GYMNAX_PUBLISHED[cfg.game],
    }
    _plot(path, rows, cfg)
    record.write_json(path / "result.json", result, stamp)
    means = ", ".join(f"{v['mean']:.2f}" for v in result["test"]["per_seed"].values())
    log(f"test returns per seed ({cfg.test_episodes} sampled episodes each): {means}")
    log(f"done: {path}")
    return result


# ---------------------------------------------------------------------------------------------
# Speed: the compiled loop against the same agent stepped from the host


def bench(cfg: Config, updates: int, log: Callable = _log) -> dict:
    """Env steps per second of one seed's training, ``updates`` updates after a warm-up: the
    whole update as one jitted call, and the same ``env_step`` and ``learn`` jitted apart and
    called from a Python loop, one env step (of every env) a call."""
    cfg = check(dataclasses.replace(cfg, seeds=1, steps=(updates + 1) * cfg.num_envs * cfg.rollout))
    agent = make_agent(cfg)
    per_update = cfg.num_envs * cfg.rollout
    runner = init_seeds(agent, seed_keys(cfg))

    run = compiled_chunk(agent, updates)
    jax.block_until_ready(run(runner))  # compile
    t = time.perf_counter()
    jax.block_until_ready(run(runner))
    compiled = updates * per_update / (time.perf_counter() - t)

    one = jax.tree.map(lambda a: a[0], runner)
    step, learn = jax.jit(agent.env_step), jax.jit(agent.learn)

    def host_update(r):
        traj = []
        for _ in range(cfg.rollout):
            r, tr = step(r, None)
            traj.append(tr)
        return learn(r, jax.tree.map(lambda *xs: jnp.stack(xs), *traj))

    jax.block_until_ready(host_update(one))  # compile
    t = time.perf_counter()
    r = one
    for _ in range(updates):
        r, _ = host_update(r)
    jax.block_until_ready(r)
    host = updates * per_update / (time.perf_counter() - t)
    log(
        f"{cfg.encoder}: compiled {compiled:,.0f} env-steps/s, "
        f"host-stepped {host:,.0f} ({compiled / host:.2f}x)"
    )
    return {"compiled_steps_per_s": compiled, "host_steps_per_s": host, "ratio": compiled / host}


# ---------------------------------------------------------------------------------------------
# Command line


def parse(argv: list[str]) -> tuple[Config, argparse.Namespace]:
    p = argparse.ArgumentParser(prog="jax_native.py", description=__doc__.split("\n\n")[0])
    fields = dataclasses.fields(Config)
    for f in fields:
        p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    p.add_argument("--bench", action="store_true", help="time compiled against host-stepped")
    p.add_argument("--bench-updates", type=int, default=3)
    p.add_argument("--bench-encoders", nargs="+", default=list(ENCODERS))
    args = p.parse_args(argv)
    cfg = Config(**{f.name: getattr(args, f.name) for f in fields})
    return cfg, args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg, args = parse(argv)
        check(cfg)
        if args.bench:
            stamp = record.begin(root=ROOT)
            rows = {
                e: bench(dataclasses.replace(cfg, encoder=e), args.bench_updates)
                for e in args.bench_encoders
            }
            out = Path(cfg.out) / f"bench_{cfg.game}.json"
            out.parent.mkdir(parents=True, exist_ok=True)
            body = {
                "game": cfg.game,
                "updates": args.bench_updates,
                "num_envs": cfg.num_envs,
                "rollout": cfg.rollout,
                "devices": [str(d) for d in jax.devices()],
                "encoders": rows,
            }
            record.write_json(out, body, stamp)
            print(f"wrote {out}")
        else:
            train(cfg)
    except SettingsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the last checkpoint stays; the same command resumes", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
