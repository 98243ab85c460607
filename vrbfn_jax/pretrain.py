"""Auto's autoencoder (paper, section 5, method III): frames gathered with random actions, then
pre-trained once per env and extractor seed and cached for every PPO seed that needs it.

Place in the data flow: random-action envs -> **frames** -> autoencoder training -> the cached
params that ``agent.auto`` loads as its frozen extractor.

The cache, ``<runs>/<env>/auto/pretrained/seed<k>/``, holds ``config.json`` (what the cache was
made with: a different config is refused, as a run directory's), ``frames.npy`` (the data set,
kept so an interrupted pretraining resumes without gathering again), Orbax ``checkpoints/`` (one
per epoch, all kept: pretraining resumes from the last, and a config that stops sooner loads its
own), ``losses.json`` (the loss history and the epoch used), ``loss.png`` (train and held-out
reconstruction MSE), ``reconstructions.png`` (the paper's Figure 11) and, once an auto run has
kept its agent, ``autoencoder.safetensors``: the autoencoder at the pass used, which every auto
agent file of the cache names by its sha256 (the agents keep their heads alone), and which, in a
cache without its checkpoints (a committed one), serves new PPO seeds as the checkpoint would.

How long: passes until the held-out MSE gains less than ``auto.plateau`` in one, at most
``auto.epochs`` (:func:`stop_epoch`).

Randomness: frames from env seeds ``SeedSequence([k, 2])`` and actions and skips from
``default_rng([k, 2, 1])`` (training uses branch 0, evaluation 1); the autoencoder's init and
minibatch order from ``jax.random.key(k)``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from vrbfn_jax import cnn, lock, record, rundir
from vrbfn_jax import config as C
from vrbfn_jax.envs.vector import VectorEnv

DATA_BRANCH = 2


def cache_path(cfg: C.TrainConfig) -> Path:
    return Path(cfg.runs).resolve() / cfg.env / "auto" / "pretrained" / f"seed{cfg.auto.seed}"


def gather_kwargs(plan: C.Plan) -> dict:
    """The env as the frames are gathered: ViZDoom at frame skip 1, so that the random skip
    counts engine tics (paper: "random skip frames between 1 and 10")."""
    kwargs = dict(plan.env_kwargs)
    if "frame_skip" in kwargs:
        kwargs["frame_skip"] = 1
    return kwargs


# How long pretraining runs, not what it computes: pass e's params are the same whatever these
# say (minibatch orders are drawn per pass), so they stay out of the cache's identity.
LENGTH_FIELDS = ("epochs", "plateau")


def cache_config(plan: C.Plan) -> dict:
    """What decides the autoencoder: the env's frames and the pretraining settings."""
    cfg = plan.cfg
    auto = {k: v for k, v in dataclasses.asdict(cfg.auto).items() if k not in LENGTH_FIELDS}
    return {"env": cfg.env, "env_kwargs": gather_kwargs(plan), "auto": auto}


def stop_epoch(heldout: list[float], epochs: int, plateau: float) -> int | None:
    """The pass whose params ``auto`` uses, from the held-out MSE before training
    (``heldout[0]``) and after each pass so far: the first pass that lowered it by less than
    ``plateau`` of the one before, else pass ``epochs``; None while neither has been reached."""
    done = len(heldout) - 1
    for e in range(1, min(done, epochs) + 1):
        if plateau > 0 and heldout[e] > (1.0 - plateau) * heldout[e - 1]:
            return e
    return epochs if done >= epochs else None


def _model(cfg: C.TrainConfig) -> cnn.AutoEncoder:
    return cnn.AutoEncoder(cfg.auto.latent, cnn.latent_side(cfg.obs_size))


def gather_frames(
    env: str,
    env_kwargs: dict,
    n_frames: int,
    max_skip: int,
    seed: int,
    num_envs: int = 8,
    num_workers: int = 0,
    progress: bool = False,
    on_kept=None,
) -> np.ndarray:
    """``n_frames`` frames, uint8[n, H, W, C]: each env repeats a uniform random action for a
    uniform 1..max_skip steps, then its frame is kept (the paper's random frame skip).

    ``on_kept(vector_env, envs)``, if given, is called after each step with the indices of the
    envs whose frames were just kept, in order (a diagnostic's look at their state)."""
    rng = np.random.default_rng([seed, DATA_BRANCH, 1])
    out = None
    kept = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_frames, desc="auto: gathering frames", unit="frame", unit_scale=True)
    with VectorEnv(
        env, num_envs, num_workers, seed=[seed, DATA_BRANCH], env_kwargs=env_kwargs
    ) as v:
        v.reset()
        n_act = v.single_action_space.n
        actions = rng.integers(0, n_act, num_envs)
        left = rng.integers(1, max_skip + 1, num_envs)
        while kept < n_frames:
            obs, *_ = v.step(actions)
            left -= 1
            ready = np.flatnonzero(left == 0)[: n_frames - kept]
            if out is None:
                out = np.zeros((n_frames, *obs.shape[1:]), np.uint8)
            out[kept : kept + len(ready)] = obs[ready]
            kept += len(ready)
            if on_kept is not None and len(ready):
                on_kept(v, ready)
            if bar is not None:
                bar.update(len(ready))
            done = left <= 0
            actions[done] = rng.integers(0, n_act, int(done.sum()))
            left[done] = rng.integers(1, max_skip + 1, int(done.sum()))
    if bar is not None:
        bar.close()
    return out


def _refuse_or_reset(path: Path, plan: C.Plan, log) -> None:
    cfg = plan.cfg
    diffs = rundir.compare(path, cache_config(plan))
    if not diffs:
        return
    if not cfg.overwrite:
        raise C.ConfigError(
            f"{path} holds an autoencoder pre-trained with a different config "
            f"({'; '.join(diffs)}); pass --overwrite to replace it, or choose another "
            "--auto.seed or --runs"
        )
    log(f"--overwrite: removing the pretraining cache {path}")
    lock.clear(path)


def _split(frames: np.ndarray, heldout: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the training and held-out frames (a seeded shuffle)."""
    idx = np.random.default_rng([seed, DATA_BRANCH, 2]).permutation(len(frames))
    n_val = max(1, int(round(heldout * len(frames))))
    return idx[n_val:], idx[:n_val]


def _like(cfg: C.TrainConfig):
    model = _model(cfg)
    params = model.init(
        jax.random.fold_in(jax.random.key(cfg.auto.seed), 0),
        jnp.zeros((1, cfg.obs_size, cfg.obs_size, 3), jnp.uint8),
    )
    return model, params, optax.adam(cfg.auto.lr)


def _read_losses(path: Path) -> dict | None:
    f = path / "losses.json"
    return json.loads(f.read_text()) if f.exists() else None


def ensure(plan: C.Plan, log=print, progress: bool | None = None) -> Path:
    """Pre-trains ``cfg``'s autoencoder until :func:`stop_epoch` unless the cache holds that
    pass already (a cache trained further serves it as it is). Returns the cache path.

    The cache is shared by every PPO seed: one command builds it at a time, holding its lock;
    another auto run waits for it (a sweep's auto cells start together), then reuses it."""
    cfg = plan.cfg
    with lock.hold(cache_path(cfg), cfg.break_lock, log, wait=True):
        return _ensure(plan, log, progress)


def _ensure(plan: C.Plan, log, progress: bool | None) -> Path:
    cfg = plan.cfg
    stamp = record.begin()
    path = cache_path(cfg)
    _refuse_or_reset(path, plan, log)
    a = cfg.auto
    done = _read_losses(path)
    if done is not None and done.get("used") == stop_epoch(done["heldout"], a.epochs, a.plateau):
        # A committed cache keeps no checkpoints, but its kept autoencoder is that pass's
        # params exactly, so every PPO seed can train on it without pre-training again.
        if _has_pass(path, done["used"]) or _kept_pass(path) == done["used"]:
            return path
        # Otherwise every PPO seed would fail at load time; the pass is rebuilt instead, from
        # the kept frames if they are there.
        log(
            f"auto: {path / 'losses.json'} names epoch {done['used']}, but neither its "
            f"checkpoint nor {KEPT} at that epoch is in the cache: pre-training again"
        )
    use_bar = sys.stderr.isatty() if progress is None else progress
    path.mkdir(parents=True, exist_ok=True)
    record.write_json(path / "config.json", {"config": cache_config(plan)}, stamp)
    t0 = time.perf_counter()
    frames = _frames(plan, path, log, use_bar)
    train_idx, val_idx = _split(frames, a.heldout, a.seed)
    model, params, history, used = _pretrain(cfg, path, frames, train_idx, val_idx, log, use_bar)
    gain = 1.0 - history["heldout"][used] / history["heldout"][used - 1]
    why = "the held-out plateau" if used < a.epochs else f"the most epochs, {a.epochs}"
    log(f"auto: using epoch {used} ({why}; held-out gain of that pass {gain:.1%})")
    _plot(path, history, used, frames[val_idx[:8]], model, params, cfg.env)
    losses = {
        **history,
        "used": used,
        "wall_s": round(time.perf_counter() - t0, 1),
        "steps": used * max(1, len(train_idx) // a.batch_size),
    }
    record.write_json(path / "losses.json", losses, stamp)
    log(f"auto: pre-trained ({losses['wall_s']:.0f} s this call): {path}")
    return path


def _has_pass(path: Path, epoch: int) -> bool:
    """Whether the cache holds the checkpoint of pass ``epoch``."""
    if not (path / "checkpoints").is_dir():
        return False  # and no empty folder is made in a committed cache
    ckpt = rundir.Checkpoints(path, keep=None)
    try:
        return epoch in ckpt.steps()
    finally:
        ckpt.close()


def _frames(plan: C.Plan, path: Path, log, use_bar: bool) -> np.ndarray:
    """The cache's random-action frames, gathered once (``frames.npy``, whole or absent)."""
    cfg, a = plan.cfg, plan.cfg.auto
    data = path / "frames.npy"
    if data.exists():
        return np.load(data)
    log(f"auto: gathering {a.frames:,} random-action frames (skip 1..{a.max_skip}) ...")
    frames = gather_frames(
        cfg.env,
        gather_kwargs(plan),
        a.frames,
        a.max_skip,
        a.seed,
        cfg.num_envs,
        plan.num_workers,
        use_bar,
    )
    np.save(path / "frames.tmp.npy", frames)
    (path / "frames.tmp.npy").rename(data)
    return frames


def _steps(model, tx, frames: np.ndarray, val_idx: np.ndarray):
    """The jitted Adam step on a minibatch, and the held-out MSE of a params tree."""

    def loss_fn(p, x):
        return cnn.reconstruction_loss(model.apply(p, x), x)

    @jax.jit
    def step(p, o, x):
        loss, g = jax.value_and_grad(loss_fn)(p, x)
        upd, o = tx.update(g, o, p)
        return optax.apply_updates(p, upd), o, loss

    eval_loss = jax.jit(loss_fn)

    def heldout_loss(p) -> float:
        chunks = np.array_split(val_idx, max(1, len(val_idx) // 1024))
        return float(
            sum(float(eval_loss(p, jnp.asarray(frames[np.sort(c)]))) * len(c) for c in chunks)
            / len(val_idx)
        )

    return step, heldout_loss


def _pretrain(cfg: C.TrainConfig, path, frames, train_idx, val_idx, log, use_bar):
    """Passes over the frames until :func:`stop_epoch`, each checkpointed in the cache (resumed
    from the last): ``(model, the params of the pass used, history, that pass)``."""
    a = cfg.auto
    model, params, tx = _like(cfg)
    key = jax.random.key(a.seed)
    steps_per_epoch = max(1, len(train_idx) // a.batch_size)
    opt_state = tx.init(params)
    step, heldout_loss = _steps(model, tx, frames, val_idx)
    ckpt = rundir.Checkpoints(path, keep=None)  # every pass: a shorter config loads its own
    found = ckpt.restore_latest({"params": params, "opt": opt_state}, log=log)
    if found is not None:
        _, tree, meta = found
        params, opt_state, history = tree["params"], tree["opt"], meta["history"]
        log(f"auto: resuming pretraining after epoch {history['epoch'][-1]}")
    else:
        history = {"epoch": [0], "train": [None], "heldout": [heldout_loss(params)]}
    start = history["epoch"][-1]
    log(
        f"auto: up to {a.epochs} epochs of {steps_per_epoch} steps (batch {a.batch_size}, "
        f"lr {a.lr}), stopping at a held-out gain under {a.plateau:.0%}; "
        f"held-out MSE before: {history['heldout'][0]:.5f}"
    )
    bar = None
    if use_bar and stop_epoch(history["heldout"], a.epochs, a.plateau) is None:
        from tqdm import tqdm

        bar = tqdm(
            total=a.epochs * steps_per_epoch,
            initial=start * steps_per_epoch,
            desc="auto: pretraining",
            unit="step",
        )
    try:
        epoch = start
        while stop_epoch(history["heldout"], a.epochs, a.plateau) is None:
            order = np.asarray(
                jax.random.permutation(jax.random.fold_in(key, 1 + epoch), len(train_idx))
            )
            losses = []
            for s in range(steps_per_epoch):
                batch = np.sort(train_idx[order[s * a.batch_size : (s + 1) * a.batch_size]])
                params, opt_state, loss = step(params, opt_state, jnp.asarray(frames[batch]))
                losses.append(loss)
                if bar is not None:
                    bar.update(1)
            epoch += 1
            history["epoch"].append(epoch)
            history["train"].append(float(np.mean(jax.device_get(losses))))
            history["heldout"].append(heldout_loss(params))
            log(
                f"auto: epoch {epoch}/{a.epochs}  train MSE {history['train'][-1]:.5f}  "
                f"held-out MSE {history['heldout'][-1]:.5f}"
            )
            ckpt.save(epoch, {"params": params, "opt": opt_state}, {"history": history})
        used = stop_epoch(history["heldout"], a.epochs, a.plateau)
        if used != epoch:  # the cache was trained further than this config asks
            params = ckpt.restore(used, {"params": params, "opt": opt_state})[0]["params"]
    finally:
        if bar is not None:
            bar.close()
        ckpt.close()
    return model, params, history, used


KEPT = "autoencoder.safetensors"


def _kept_pass(path: Path) -> int | None:
    """The pass whose params the cache's :data:`KEPT` file holds (None without one): the epoch
    in its metadata, or, in a file written before it carried one, the pass the cache's own
    pretraining chose (``losses.json``'s ``used``), the pass :func:`names` wrote it at."""
    f = path / KEPT
    if not f.is_file():
        return None
    from safetensors import safe_open

    meta = safe_open(str(f), framework="numpy").metadata() or {}
    if "epoch" in meta:
        return int(meta["epoch"])
    done = _read_losses(path)
    return None if done is None else done.get("used")


def _read_kept(f: Path) -> dict:
    """A :data:`KEPT` file's params tree (encoder and decoder), as jax arrays."""
    from safetensors.numpy import load_file

    flat = load_file(str(f))
    tree = traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})
    return jax.tree.map(jnp.asarray, tree)


def _used(cfg: C.TrainConfig, path: Path) -> int:
    """The pass :func:`stop_epoch` chooses from the cache's ``losses.json``; refused in one
    line while the cache has not reached it."""
    done = _read_losses(path)
    used = None if done is None else stop_epoch(done["heldout"], cfg.auto.epochs, cfg.auto.plateau)
    if used is None:
        raise C.ConfigError(f"no pre-trained autoencoder in {path}; run the auto method first")
    return used


def _pass_params(cfg: C.TrainConfig, path: Path) -> dict:
    """The params of the pass :func:`stop_epoch` chooses, from the cache's checkpoints, or from
    its :data:`KEPT` file where that holds the pass and the checkpoints are gone (a committed
    cache)."""
    used = _used(cfg, path)
    if not _has_pass(path, used) and _kept_pass(path) == used:
        return _read_kept(path / KEPT)
    _, like, tx = _like(cfg)
    ckpt = rundir.Checkpoints(path, keep=None)
    try:
        tree, _ = ckpt.restore(used, {"params": like, "opt": tx.init(like)})
    finally:
        ckpt.close()
    return tree["params"]


def _sha256(f: Path) -> str:
    return hashlib.sha256(f.read_bytes()).hexdigest()


def names(cfg: C.TrainConfig) -> dict:
    """What an auto agent file records of the autoencoder it was trained with: its cache
    (relative to the runs folder) and the sha256 of the cache's ``autoencoder.safetensors``,
    the whole autoencoder (encoder and decoder) at the pass used, written here if missing."""
    path = cache_path(cfg)
    f = path / KEPT
    if not f.exists():
        from safetensors.numpy import save

        flat = traverse_util.flatten_dict(_pass_params(cfg, path), sep="/")
        tensors = {k: np.asarray(v) for k, v in flat.items()}
        record.write_text(f, save(tensors, metadata={"epoch": str(_used(cfg, path))}))
    rel = path.relative_to(Path(cfg.runs).resolve())
    return {"pretrained": rel.as_posix(), "sha256": _sha256(f)}


def _find(cfg: C.TrainConfig, named: dict) -> Path:
    """The cache that holds the autoencoder ``named`` (:func:`names`): the one it names, or a
    sibling with the same file (a cache renamed when committed, ``seed0-<machine type>``)."""
    home = cache_path(cfg)
    for path in [home, *sorted(home.parent.glob("*"))]:
        f = path / KEPT
        if f.is_file() and _sha256(f) == named["sha256"]:
            return f
    raise C.ConfigError(
        f"the autoencoder this agent was trained with ({named['pretrained']}/{KEPT}, sha256 "
        f"{named['sha256'][:12]}) is in no cache under {home.parent}; copy that cache there"
    )


def load(cfg: C.TrainConfig, named: dict | None = None) -> dict:
    """The pre-trained autoencoder's params at :func:`stop_epoch` (:func:`ensure` must have
    run), or, given ``named`` (an agent file's record, :func:`names`), those of the cache that
    holds exactly that autoencoder."""
    if not named:
        return _pass_params(cfg, cache_path(cfg))
    return _read_kept(_find(cfg, named))


def _plot(
    path: Path, history: dict, used: int, frames: np.ndarray, model, params, env: str
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    ax.plot(history["epoch"][1:], history["train"][1:], "o-", label="train (epoch mean)")
    ax.plot(history["epoch"], history["heldout"], "s-", label="held-out")
    ax.axvline(used, color="0.5", ls=":", label=f"used: epoch {used}")
    ax.set_yscale("log")
    ax.set_xlabel("epoch (one pass over the frames)")
    ax.set_ylabel("reconstruction MSE")
    ax.set_title(f"{env}: auto's autoencoder")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path / "loss.png", dpi=110)
    plt.close(fig)

    recon = np.clip(np.asarray(model.apply(params, jnp.asarray(frames))), 0.0, 1.0)
    n = len(frames)
    fig, axes = plt.subplots(2, n, figsize=(1.5 * n, 3.3))
    for i in range(n):
        for row, img in ((0, frames[i] / 255.0), (1, recon[i])):
            axes[row, i].imshow(img)
            axes[row, i].axis("off")
    axes[0, 0].set_title("held-out frames", loc="left", fontsize=9)
    axes[1, 0].set_title(f"reconstructions (epoch {used})", loc="left", fontsize=9)
    fig.tight_layout()
    fig.savefig(path / "reconstructions.png", dpi=110)
    plt.close(fig)
