"""The training run's config: one frozen dataclass, documented field by field.

``python -m experiments.train --help`` shows every field (tyro). Per-env defaults follow the
paper: 64x64 RGB, frame skip 4, 334 fields x 3 colours = 1002 features, sigma_xy in
[0.005, 0.1], sigma_z = 0.1, separate 128-unit actor and critic.
"""

from __future__ import annotations

import dataclasses

from vrbfn_jax.envs import ENV_IDS, THREADED
from vrbfn_jax.ppo import PPOConfig

METHODS = ("vrbfn",)
PIPELINE_PPO = {"lr": 3e-4, "epochs": 10, "num_minibatches": 16}
EVAL_POLICIES = ("greedy", "sample")


@dataclasses.dataclass(frozen=True)
class VRBFNConfig:
    """The fixed VRBFN extractor (paper, section 3.1)."""

    num_fields: int = 334
    """Receptive fields; x 3 colour RBFs = the paper's 1002 features."""
    sigma_xy_min: float = 0.005
    """Smallest spatial standard deviation (paper: 0.005)."""
    sigma_xy_max: float = 0.1
    """Largest spatial standard deviation (paper: 0.1)."""
    sigma_z: float = 0.1
    """Intensity width of each colour RBF (paper: 0.1)."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train VRBFN + PPO on one of the paper's tasks, then evaluate it the paper's way."""

    env: str = "hgs"
    """Task: dtc, hgs, mwh, loc or reach."""
    method: str = "vrbfn"
    """Feature extractor. vrbfn for now; the paper's baselines come later."""
    seed: int = 0
    """The one seed: params, actions, minibatches and env seeds all derive from it."""
    steps: int = 1_000_000
    """Env steps to train for (the paper's budget: one million)."""
    eval_episodes: int = 1000
    """Test episodes after training, on seeds disjoint from training (paper: 1000)."""
    eval_policy: str = "greedy"
    """greedy (the most probable action, as the paper) or sample."""
    runs: str = "runs"
    """Root folder; the run lives in <runs>/<env>/<method>/seed<k>/."""
    num_envs: int = 8
    """Parallel envs."""
    num_workers: int | None = None
    """Worker processes stepping the envs; 0 steps them in this process. Default: 0 for the
    ViZDoom tasks, whose engines are processes of their own that threads here step at once
    (faster than workers on 2 cores: no pipe round trip per step), and 2 for PyBullet, which
    computes under the GIL (one worker per core)."""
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
    """Start afresh in a run directory that holds a different config."""
    vrbfn: VRBFNConfig = dataclasses.field(default_factory=VRBFNConfig)
    """The extractor."""
    ppo: PPOConfig = dataclasses.field(default_factory=lambda: PPOConfig(**PIPELINE_PPO))
    """The learner. The pipeline takes Stable-Baselines3's PPO defaults for the update size
    (lr 3e-4, 10 epochs, minibatches of 64), not the Atari ones of ``PPOConfig``: on fixed
    features an update is cheap, and on dtc's training curve (seed 0, 200k steps) they reached
    a native return of 5.2 against 2.4."""


class ConfigError(ValueError):
    """A bad setting, reported as one line."""


def validate(cfg: TrainConfig) -> TrainConfig:
    if cfg.env not in ENV_IDS:
        raise ConfigError(f"unknown ENV {cfg.env!r}; valid: {', '.join(ENV_IDS)}")
    if cfg.method not in METHODS:
        raise ConfigError(f"unknown METHOD {cfg.method!r}; valid: {', '.join(METHODS)}")
    if cfg.eval_policy not in EVAL_POLICIES:
        raise ConfigError(
            f"unknown eval policy {cfg.eval_policy!r}; valid: {', '.join(EVAL_POLICIES)}"
        )
    positive = ("steps", "num_envs", "rollout_steps", "checkpoint_every")
    for name in positive:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{name.upper()} must be > 0, got {getattr(cfg, name)}")
    if cfg.eval_episodes < 0:
        raise ConfigError(f"EVAL_EPISODES must be >= 0, got {cfg.eval_episodes}")
    workers = num_workers(cfg)
    if workers < 0 or (workers and cfg.num_envs % workers):
        raise ConfigError(f"num_workers={workers} must be 0 or divide num_envs={cfg.num_envs}")
    if (cfg.num_envs * cfg.rollout_steps) % cfg.ppo.num_minibatches:
        raise ConfigError(
            f"num_envs x rollout_steps = {cfg.num_envs * cfg.rollout_steps} must be divisible "
            f"by ppo.num_minibatches = {cfg.ppo.num_minibatches}"
        )
    if cfg.obs_size < 8:
        raise ConfigError(f"obs_size must be >= 8, got {cfg.obs_size}")
    if cfg.steps < cfg.num_envs * cfg.rollout_steps:
        raise ConfigError(
            f"STEPS={cfg.steps} is less than one rollout "
            f"(num_envs x rollout_steps = {cfg.num_envs * cfg.rollout_steps})"
        )
    return cfg


def num_workers(cfg: TrainConfig) -> int:
    """The worker processes the run uses (``num_workers``, or the env's default)."""
    if cfg.num_workers is not None:
        return cfg.num_workers
    return 0 if cfg.env in THREADED else 2


def num_updates(cfg: TrainConfig) -> int:
    return cfg.steps // (cfg.num_envs * cfg.rollout_steps)


def env_kwargs(cfg: TrainConfig) -> dict:
    kwargs = {"obs_size": cfg.obs_size}
    if cfg.env in ("dtc", "hgs", "mwh"):
        kwargs["frame_skip"] = cfg.frame_skip
        kwargs["render_hud"] = cfg.render_hud
    return kwargs


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


# Fields that change where a run lives or how it is driven, not what it computes.
NOT_COMPARED = ("runs", "overwrite", "eval_episodes", "eval_policy", "num_workers")


def differences(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """The fields (dotted names) whose values differ between two config dicts."""
    out = []
    for key in sorted(set(saved) | set(current)):
        if not prefix and key in NOT_COMPARED:
            continue
        a, b = saved.get(key), current.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return out
