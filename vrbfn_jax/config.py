"""The training run's config: one frozen dataclass, documented field by field.

``python -m experiments.train --help`` shows every field (tyro). Per-env defaults follow the
paper: 64x64 RGB, frame skip 4, 334 fields x 3 colours = 1002 features, sigma_xy in
[0.005, 0.1], sigma_z = 0.1, separate 128-unit actor and critic.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import NamedTuple

from vrbfn_jax.envs import ENV_IDS, THREADED
from vrbfn_jax.ppo import PPOConfig

METHODS = ("vrbfn", "cnn", "cnn_auto", "auto", "cnn_rdm", "resnet", "random", "vrbfn_learned")
# Trained end to end from frames: the rollout stores frames, and PPO takes PPOConfig's defaults.
TRAINABLE = ("cnn", "cnn_auto", "vrbfn_learned")
VRBFN_METHODS = ("vrbfn", "vrbfn_learned")
PIPELINE_PPO = {"lr": 3e-4, "epochs": 10, "num_minibatches": 16}
EVAL_POLICIES = ("greedy", "sample")
RESNET_ENV_VAR = "VRBFN_RESNET_WEIGHTS"


@dataclasses.dataclass(frozen=True)
class VRBFNConfig:
    """The VRBFN extractor (paper, section 3.1): fixed (vrbfn), or trained (vrbfn_learned)."""

    num_fields: int = 334
    """Receptive fields; x 3 colour RBFs = the paper's 1002 features."""
    sigma_xy_min: float = 0.005
    """Smallest spatial standard deviation (paper: 0.005)."""
    sigma_xy_max: float = 0.1
    """Largest spatial standard deviation (paper: 0.1)."""
    sigma_z: float = 0.1
    """Intensity width of each colour RBF (paper: 0.1)."""
    tile: int = 0
    """0: the dense masks (``extract.extract``). T > 0: the masks cut into
    T x T-pixel tiles, each field computed only where its mask has weight
    (``extract.extract_tiled``): the same features to float32 rounding, faster when acting on
    a few frames per core (``--actors``). It must divide obs_size. Floats differ from 0, so a
    run does not repeat a tile=0 run bit for bit. vrbfn only: learned fields move off tiles."""
    lr: float = 1e-2
    """vrbfn_learned: Adam learning rate of the fields (centre logits, log widths, colour-centre
    logits and log colour widths), annealed as PPO's if ppo.anneal_lr. The fields' gradient is
    kept out of the heads' global-norm clipping. 0 leaves the fields as drawn. 1e-2 had the
    best training curve of 1e-3, 3e-3 and 1e-2 (hgs, seed 100, 200k steps; no test episodes:
    results/learned/README.md)."""
    prune: float = 0.0
    """tau > 0: before training, drop the fields whose largest activation over 1000
    random-action frames of training seeds is below tau (``vrbfn_jax.dark``); the heads are
    built on the fields kept. 0: keep all."""
    regenerate: float = 0.0
    """tau > 0: before training, redraw those dark fields instead, from the same distribution,
    until every field is active at tau or 10 rounds have passed. 0: keep the first draw."""


@dataclasses.dataclass(frozen=True)
class CNNConfig:
    """The paper's CNN-based baselines (section 5: methods I, II and V)."""

    recon_coef: float = 1.0
    """cnn_auto: weight of the reconstruction MSE (frames in [0, 1]) added to the PPO loss.
    The paper gives none; 1 puts it on the scale of the policy loss."""
    rdm_std: float = 0.1
    """cnn_rdm: standard deviation of the N(0, std) conv weights, never trained (paper: 0.1)."""


@dataclasses.dataclass(frozen=True)
class AutoConfig:
    """auto: the autoencoder pre-trained on random-action frames, then frozen (method III).

    Pretraining runs once per env, extractor seed and this config, cached in
    ``<runs>/<env>/auto/pretrained/seed<seed>/``; every PPO seed reuses it."""

    seed: int = 0
    """Extractor seed: the frames gathered and the autoencoder's init. Not the PPO seed."""
    frames: int = 200_000
    """Frames gathered with uniform random actions (paper: 200k)."""
    max_skip: int = 10
    """Each frame follows a random action repeated 1..max_skip env steps (paper: 1 to 10)."""
    epochs: int = 12
    """Most passes over the frames. The paper's 100k passes cannot run here (one pass takes
    about 4 minutes on 2 cores); pretraining stops earlier at the held-out plateau."""
    plateau: float = 0.05
    """Pretraining stops after the first pass that lowers the held-out MSE by less than this
    share of the one before; 0 always runs ``epochs``. ``epochs`` and ``plateau`` say how long,
    not what: the cache keeps every pass, so changing them reuses it (or trains on)."""
    batch_size: int = 256
    """Minibatch (paper: 256)."""
    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""
    latent: int = 512
    """Size of the linear bottleneck: the heads' input (512 fits the paper's 131k)."""
    heldout: float = 0.05
    """Share of the frames kept out of training, for the held-out loss."""


@dataclasses.dataclass(frozen=True)
class ResNetConfig:
    """resnet: torchvision's ResNet18 with ImageNet weights, frozen (method VI)."""

    weights: str = ""
    """A torchvision resnet18 ImageNet state dict as .safetensors; empty: the VRBFN_RESNET_WEIGHTS
    env var. Make it with
    python -m experiments.tools.convert_resnet resnet18.pth resnet18.safetensors."""

    def weights_path(self) -> str:
        return self.weights or os.environ.get(RESNET_ENV_VAR, "")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train VRBFN + PPO on one of the paper's tasks, then evaluate it the paper's way."""

    env: str = "hgs"
    """Task: dtc, hgs, mwh, loc or reach."""
    method: str = "vrbfn"
    """vrbfn, or a baseline of the paper: cnn, cnn_auto, auto, cnn_rdm, resnet, random; or
    vrbfn_learned, VRBFN whose fields PPO trains (the paper's open question)."""
    seed: int = 0
    """The one seed: params, actions, minibatches and env seeds all derive from it."""
    steps: int = 1_000_000
    """Env steps to train for (the paper's budget: one million)."""
    eval_episodes: int = 1000
    """Test episodes after training, on seeds disjoint from training (paper: 1000)."""
    eval_policy: str = "greedy"
    """greedy (the most probable action, as the paper) or sample."""
    runs: str = "runs"
    """Root folder; the run lives in <runs>/<env>/<method>/seed<k>/ (with a label:
    <runs>/<env>/<method>-<label>/seed<k>/)."""
    label: str = ""
    """A name for a variant of the method (other settings, same method): its runs live apart,
    in <method>-<label>/, and make tables gives them a row of their own, "method (label)".
    Letters, digits, '_' and '.'."""
    num_envs: int = 8
    """Parallel envs."""
    num_workers: int | None = None
    """Worker processes stepping the envs; 0 steps them in this process. Default: 0 for the
    ViZDoom tasks, whose engines are processes of their own that threads here step at once
    (faster than workers on 2 cores: no pipe round trip per step), and 2 for PyBullet, which
    computes under the GIL (one worker per core)."""
    actors: int = 0
    """Where the policy acts. 0: in the trainer's process, on all num_envs frames at once, the
    env threads or workers stepping between. W > 0: in W
    actor processes, each pinned to its share of the CPUs with num_envs/W envs and a JAX of its
    own on the CPU, acting and stepping for a whole rollout while the trainer waits to update
    (Sample Factory's rollout workers; num_workers is then unused). 2 trains hgs x1.25 faster on the
    2-core VMs (results/README.md). Same PPO, other floats: a run with W actors does not
    reproduce one with 0 bit for bit, so W is compared on resume. W must divide num_envs."""
    pin_cpus: bool = True
    """Share the CPUs out among the env workers, or among the threads that step the ViZDoom
    engines in this process, each pinned with its engines to its CPU: on 2-core machines this
    saves the cross-CPU wake-ups that cost a third of the simulation time. Results do
    not depend on it; --no-pin-cpus leaves placement to the scheduler."""
    rollout_steps: int = 128
    """Steps per env between PPO updates (T); a batch is num_envs x rollout_steps."""
    obs_size: int = 64
    """Side of the square RGB observation (paper: 64)."""
    frame_skip: int = 4
    """ViZDoom frame skip (paper: 4). Ignored by the PyBullet tasks."""
    render_hud: bool = True
    """ViZDoom: draw the status bar (health, ammo, face) into the frames, as the paper's remark
    that the agent's life is "difficult to obtain on the screen" implies. The scenarios' own
    configs leave it off; so does --no-render-hud. Off, hgs stays at random level: its health
    is not on screen. Ignored by the PyBullet tasks."""
    checkpoint_every: int = 100
    """Updates between checkpoints (about a minute at full speed here). Envs are re-seeded at
    each checkpoint, so that a run resumed from one replays the uninterrupted run exactly."""
    overwrite: bool = False
    """Start afresh in a run directory that holds a different config, or whose config.json,
    metrics.csv or eval.json cannot be read."""
    break_lock: bool = False
    """Take over the run directory's lock (``.lock``) from the command that holds it, even on
    another host. Only once that command is known to have stopped: two writers ruin a run."""
    vrbfn: VRBFNConfig = dataclasses.field(default_factory=VRBFNConfig)
    """The VRBFN extractor."""
    cnn: CNNConfig = dataclasses.field(default_factory=CNNConfig)
    """cnn_auto and cnn_rdm."""
    auto: AutoConfig = dataclasses.field(default_factory=AutoConfig)
    """auto's pretraining."""
    resnet: ResNetConfig = dataclasses.field(default_factory=ResNetConfig)
    """resnet's weights."""
    ppo: PPOConfig = dataclasses.field(default_factory=lambda: PPOConfig(**PIPELINE_PPO))
    """The learner. On fixed features the pipeline takes Stable-Baselines3's PPO defaults for
    the update size (lr 3e-4, 10 epochs, minibatches of 64), not the Atari ones of
    ``PPOConfig``: an update is cheap, and on dtc's training curve (seed 0, 200k steps) they
    reached a native return of 5.2 against 2.4. The end-to-end methods (cnn, cnn_auto, and
    vrbfn_learned, which also trains on frames) default to ``PPOConfig``'s CleanRL Atari
    values (lr 2.5e-4, 4 epochs, 4 minibatches), made for PPO that trains a CNN on pixels, at
    2.5x less compute per update than 10 epochs."""


class ConfigError(ValueError):
    """A bad setting, reported as one line."""


def defaults(method: str = "vrbfn") -> TrainConfig:
    """The default config of a method: only the PPO update size depends on it."""
    if method in TRAINABLE:
        return TrainConfig(method=method, ppo=PPOConfig())
    return TrainConfig(method=method)


def validate(cfg: TrainConfig) -> TrainConfig:
    if cfg.env not in ENV_IDS:
        raise ConfigError(f"unknown ENV {cfg.env!r}; valid: {', '.join(ENV_IDS)}")
    if cfg.method not in METHODS:
        raise ConfigError(f"unknown METHOD {cfg.method!r}; valid: {', '.join(METHODS)}")
    if cfg.eval_policy not in EVAL_POLICIES:
        raise ConfigError(
            f"unknown eval policy {cfg.eval_policy!r}; valid: {', '.join(EVAL_POLICIES)}"
        )
    if cfg.label and not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.]*", cfg.label):
        raise ConfigError(
            f"--label {cfg.label!r}: use letters, digits, '_' and '.' (it names a folder), "
            "starting with a letter or digit"
        )
    if cfg.seed < 0 or cfg.auto.seed < 0:
        raise ConfigError(f"SEED must be >= 0, got {cfg.seed if cfg.seed < 0 else cfg.auto.seed}")
    positive = ("steps", "num_envs", "rollout_steps", "checkpoint_every")
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{name.upper()} must be > 0, got {getattr(cfg, name)}")
    if cfg.eval_episodes < 0:
        raise ConfigError(f"EVAL_EPISODES must be >= 0, got {cfg.eval_episodes}")
    if cfg.actors < 0 or (cfg.actors and cfg.num_envs % cfg.actors):
        raise ConfigError(f"actors={cfg.actors} must be 0 or divide num_envs={cfg.num_envs}")
    workers = _workers(cfg)
    if workers < 0 or (workers and cfg.num_envs % workers):
        raise ConfigError(f"num_workers={workers} must be 0 or divide num_envs={cfg.num_envs}")
    if (cfg.num_envs * cfg.rollout_steps) % cfg.ppo.num_minibatches:
        raise ConfigError(
            f"num_envs x rollout_steps = {cfg.num_envs * cfg.rollout_steps} must be divisible "
            f"by ppo.num_minibatches = {cfg.ppo.num_minibatches}"
        )
    if cfg.obs_size < 8:
        raise ConfigError(f"obs_size must be >= 8, got {cfg.obs_size}")
    _check_vrbfn(cfg)
    tile = cfg.vrbfn.tile
    if cfg.method == "vrbfn" and (tile < 0 or (tile and cfg.obs_size % tile)):
        allowed = [t for t in range(1, cfg.obs_size + 1) if not cfg.obs_size % t]
        raise ConfigError(
            f"vrbfn.tile={tile} must be 0 (dense masks) or divide obs_size={cfg.obs_size}: "
            f"one of {allowed}"
        )
    if cfg.method in ("cnn", "cnn_auto", "cnn_rdm", "auto") and cfg.obs_size < 36:
        raise ConfigError(f"METHOD={cfg.method} needs obs_size >= 36, got {cfg.obs_size}")
    if cfg.method == "auto":
        a = cfg.auto
        if a.frames < 2 or a.epochs < 1 or a.batch_size < 1 or a.max_skip < 1 or a.latent < 1:
            raise ConfigError(
                "auto: frames >= 2, epochs, batch_size, max_skip and latent >= 1 required"
            )
        if not 0.0 <= a.plateau < 1.0:
            raise ConfigError(f"auto.plateau must be in [0, 1), got {a.plateau}")
        if not 0 < a.heldout < 1 or a.lr <= 0:
            raise ConfigError(f"auto: heldout in (0, 1) and lr > 0 required, got {a}")
    if cfg.method == "resnet":
        weights = cfg.resnet.weights_path()
        if not weights or not Path(weights).is_file():
            where = f"{weights!r} is not a file" if weights else "no weights given"
            raise ConfigError(
                f"METHOD=resnet needs torchvision's ImageNet resnet18 weights ({where}): "
                "python -m experiments.tools.convert_resnet resnet18.pth resnet18.safetensors, "
                "then "
                f"--resnet.weights resnet18.safetensors or {RESNET_ENV_VAR}=resnet18.safetensors"
            )
        # The run records the file it used, wherever the path came from.
        cfg = dataclasses.replace(cfg, resnet=ResNetConfig(str(Path(weights).resolve())))
    if cfg.steps < cfg.num_envs * cfg.rollout_steps:
        raise ConfigError(
            f"STEPS={cfg.steps} is less than one rollout "
            f"(num_envs x rollout_steps = {cfg.num_envs * cfg.rollout_steps})"
        )
    return cfg


def _check_vrbfn(cfg: TrainConfig) -> None:
    """The VRBFN settings that a method does not use, or that cannot hold, as one line."""
    v, default = cfg.vrbfn, VRBFNConfig()
    flags = {"prune": v.prune, "regenerate": v.regenerate}
    for name, tau in flags.items():
        if not 0.0 <= tau < 1.0:
            raise ConfigError(
                f"--vrbfn.{name} {tau}: tau must be in [0, 1) (features lie in [0, 1]; 0 is off)"
            )
        if tau and cfg.method not in VRBFN_METHODS:
            raise ConfigError(
                f"--vrbfn.{name} applies to METHOD=vrbfn or vrbfn_learned, not {cfg.method}"
            )
    if v.prune and v.regenerate:
        raise ConfigError("--vrbfn.prune and --vrbfn.regenerate exclude each other: choose one")
    if not v.lr >= 0.0:
        raise ConfigError(f"--vrbfn.lr {v.lr}: the fields' learning rate must be >= 0")
    if v.lr != default.lr and cfg.method != "vrbfn_learned":
        raise ConfigError(
            f"--vrbfn.lr trains the fields of METHOD=vrbfn_learned only, not {cfg.method}"
        )
    if cfg.method == "vrbfn_learned" and v.tile:
        raise ConfigError("--vrbfn.tile is for fixed fields (METHOD=vrbfn); learned ones move")


def _workers(cfg: TrainConfig) -> int:
    """The worker processes the run uses (``num_workers``, or the env's default)."""
    if cfg.num_workers is not None:
        return cfg.num_workers
    return 0 if cfg.env in THREADED else 2


def _env_kwargs(cfg: TrainConfig) -> dict:
    kwargs = {"obs_size": cfg.obs_size}
    if cfg.env in ("dtc", "hgs", "mwh"):
        kwargs["frame_skip"] = cfg.frame_skip
        kwargs["render_hud"] = cfg.render_hud
    return kwargs


class Plan(NamedTuple):
    """What a run needs beyond its config, derived from it once, by :func:`resolve`.

    Attributes:
      cfg: the validated :class:`TrainConfig`.
      num_updates: PPO updates: ``steps // (num_envs x rollout_steps)``.
      num_workers: the env worker processes (``num_workers``, or the env's default).
      env_kwargs: what every env of the run is made with (``gymnasium.make``'s keywords).
      obs_shape: one frame's shape, ``(H, W, C)``.
      action_space: one env's gymnasium action space.
    """

    cfg: TrainConfig
    num_updates: int
    num_workers: int
    env_kwargs: dict
    obs_shape: tuple[int, ...]
    action_space: object

    @property
    def batch_steps(self) -> int:
        """Env steps per update: num_envs x rollout_steps."""
        return self.cfg.num_envs * self.cfg.rollout_steps


def resolve(cfg: TrainConfig, env_kwargs: dict | None = None) -> Plan:
    """``cfg`` validated, and everything a run derives from it. ``env_kwargs``, if given,
    replace the run's (a study's other rendering); the spaces come from one env made with them
    (``envs.spaces``)."""
    from vrbfn_jax import envs

    cfg = validate(cfg)
    kwargs = _env_kwargs(cfg) if env_kwargs is None else dict(env_kwargs)
    obs_space, action_space = envs.spaces(cfg.env, kwargs)
    updates = cfg.steps // (cfg.num_envs * cfg.rollout_steps)
    return Plan(cfg, updates, _workers(cfg), kwargs, tuple(obs_space.shape), action_space)


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(saved: dict) -> TrainConfig:
    """A saved config (``to_dict``'s, from a run's config.json) as a :class:`TrainConfig`; a
    field it lacks takes its default, one it has that no longer exists is left out."""

    def build(cls, d: dict):
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name in d:
                v = d[f.name]
                sub = _SECTION_TYPES.get(f.name) if cls is TrainConfig else None
                kw[f.name] = build(sub, v) if sub is not None else v
        return cls(**kw)

    return build(TrainConfig, saved)


_SECTION_TYPES = {
    "vrbfn": VRBFNConfig,
    "cnn": CNNConfig,
    "auto": AutoConfig,
    "resnet": ResNetConfig,
    "ppo": PPOConfig,
}


# Fields that change where a run lives or how it is driven, not what it computes.
NOT_COMPARED = (
    "runs",
    "overwrite",
    "break_lock",
    "eval_episodes",
    "eval_policy",
    "num_workers",
    "pin_cpus",
)
# Fields added since runs were first saved, with the value that a saved config without them
# ran with: such a run is the same run, not a different config.
ADDED = {"actors": 0, "vrbfn.tile": 0, "label": ""}
ADDED |= {"vrbfn.lr": VRBFNConfig.lr, "vrbfn.prune": 0.0, "vrbfn.regenerate": 0.0}
# Each method's own settings: another method's section does not change what a run computes, so a
# run is not refused for it (a new auto.* default must not orphan every vrbfn run).
SECTIONS = {"vrbfn": "vrbfn", "vrbfn_learned": "vrbfn", "cnn": "cnn", "cnn_auto": "cnn"}
SECTIONS |= {"cnn_rdm": "cnn"}
SECTIONS |= {"auto": "auto", "resnet": "resnet", "random": None}


# Fields of a section that only some of its methods read: the others' runs are not refused for
# them (a fixed vrbfn run does not depend on the fields' learning rate, nor on its default).
ONLY_FOR = {"vrbfn.lr": ("vrbfn_learned",)}


def differences(saved: dict, current: dict, prefix: str = "", method: str | None = None):
    """The fields (dotted names) whose values differ between two config dicts. At the top level
    of a run's config, the method sections other than the method's own are not compared, nor
    the fields of its own that the method does not read (:data:`ONLY_FOR`)."""
    out = []
    unused = set()
    if not prefix:
        method = current.get("method")
        if method in SECTIONS:
            unused = set(SECTIONS.values()) - {SECTIONS[method], None}
    for key in sorted(set(saved) | set(current)):
        name = prefix + key
        if not prefix and (key in NOT_COMPARED or key in unused):
            continue
        if name in ONLY_FOR and method not in ONLY_FOR[name]:
            continue
        a, b = saved.get(key, ADDED.get(name)), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{name}.", method)
        elif a != b:
            out.append(f"{name}: {a!r} -> {b!r}")
    return out
