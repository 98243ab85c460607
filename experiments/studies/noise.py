"""Robustness to noisy observations (the paper mentions it, section 7, without a table): a trained
run's test score against the level of Gaussian and of salt-and-pepper noise on its frames.

    python -m experiments.studies.noise --env hgs --seed 0 [--method M] [--eval-episodes 1000] \\
        [-- --gaussian 0.02 0.05 0.1 0.2 --salt-pepper 0.01 0.05 0.1 0.2]

Takes ``experiments.train``'s flags (they locate the run and must match its config). At each
level the agent plays ``--eval-episodes`` test episodes (the eval seeds, the run's eval policy)
seeing corrupted frames; the envs themselves are unchanged:

- **gaussian** sigma: each channel value plus N(0, sigma) on the [0, 1] scale, clipped;
- **salt-pepper** rate: that share of pixels set to black or white (half each).

Level 0 is the clean score. The noise has its own seed branch, ``SeedSequence([seed, 1, 4, k])``
for the k-th level. Writes ``study_noise.json`` and ``study_noise.png`` into the run directory.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from experiments.studies import common as _study_cli
from vrbfn_jax import config as C
from vrbfn_jax import evaluate
from vrbfn_jax import evaluate as E

GAUSSIAN = (0.02, 0.05, 0.1, 0.2)
SALT_PEPPER = (0.01, 0.05, 0.1, 0.2)
NOISE_BRANCH = 4


def gaussian(frames: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """``uint8[..., H, W, C]`` plus N(0, sigma) per value on the [0, 1] scale, clipped."""
    noisy = frames.astype(np.float32) + rng.normal(0.0, 255.0 * sigma, frames.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def salt_pepper(frames: np.ndarray, rate: float, rng: np.random.Generator) -> np.ndarray:
    """``uint8[..., H, W, C]`` with a ``rate`` share of pixels (all channels) black or white."""
    hit = rng.random(frames.shape[:-1]) < rate
    white = rng.random(frames.shape[:-1]) < 0.5
    out = frames.copy()
    out[hit & white] = 255
    out[hit & ~white] = 0
    return out


NOISES = {"gaussian": gaussian, "salt_pepper": salt_pepper}


def study(cfg: C.TrainConfig, levels: dict[str, tuple[float, ...]], log=print) -> dict:
    run = E.load_trained(cfg)
    acting = run.agent.acting
    clean = evaluate.run_eval(run.plan, acting, run.state, run.fixed, run.key)
    log(f"clean: {evaluate.format_eval(clean)}")
    curves = {}
    k = 0
    for kind, values in levels.items():
        curves[kind] = [{"level": 0.0, "eval": clean}]
        for level in values:
            k += 1
            rng = np.random.default_rng([cfg.seed, evaluate.EVAL_BRANCH, NOISE_BRANCH, k])
            fn = NOISES[kind]
            ev = evaluate.run_eval(
                run.plan,
                acting,
                run.state,
                run.fixed,
                run.key,
                see=lambda frames, t, fn=fn, level=level, rng=rng: fn(frames, level, rng),
            )
            log(f"{kind} {level}: {evaluate.format_eval(ev)}")
            curves[kind].append({"level": level, "eval": ev})
    _plot(run.path, curves, cfg)
    return {"episodes": cfg.eval_episodes, "policy": cfg.eval_policy, "curves": curves}


def _plot(path: Path, curves: dict, cfg: C.TrainConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 3.2), squeeze=False)
    for ax, (kind, points) in zip(axes[0], curves.items(), strict=True):
        x = [p["level"] for p in points]
        m = np.array([p["eval"]["native_return"]["mean"] for p in points])
        s = np.array([p["eval"]["native_return"]["std"] for p in points])
        ax.plot(x, m, "o-")
        ax.fill_between(x, m - s, m + s, alpha=0.2)
        ax.set_xlabel("sigma" if kind == "gaussian" else "share of pixels")
        ax.set_ylabel("native return")
        ax.set_title(f"{cfg.env} / {cfg.method}: {kind.replace('_', '-')} noise")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path / "study_noise.png", dpi=110)
    plt.close(fig)


def _flags(ap) -> None:
    ap.add_argument("--gaussian", type=float, nargs="*", default=list(GAUSSIAN))
    ap.add_argument("--salt-pepper", type=float, nargs="*", default=list(SALT_PEPPER))


def _study(cfg: C.TrainConfig, args, log) -> dict:
    levels = {"gaussian": tuple(args.gaussian), "salt_pepper": tuple(args.salt_pepper)}
    bad = [v for v in levels["gaussian"] if v <= 0] + [
        v for v in levels["salt_pepper"] if not 0 < v <= 1
    ]
    if bad:
        raise C.ConfigError(
            f"noise levels: --gaussian sigma > 0, --salt-pepper rate in (0, 1]; got {bad[0]}"
        )
    if cfg.eval_episodes < 1:
        raise C.ConfigError("the noise study needs --eval-episodes >= 1")
    return study(cfg, levels, log)


def main(argv=None) -> int:
    return _study_cli.main(argv, "noise", __doc__, _flags, _study)


if __name__ == "__main__":
    sys.exit(main())
