"""Robustness to resizing (paper, section 7, Table 3): a trained ViZDoom run tested on frames
rendered at 320 x 240 and rescaled to its input size, against the 160 x 120 it trained on.

    python -m experiments.studies.resize --env dtc --seed 0 [--method M] [--eval-episodes 1000] \\
        [-- --frames 1000]

Takes ``experiments.train``'s flags (they locate the run and must match its config).

1. **Test episodes** (the eval seeds, the run's eval policy) rendered at each resolution.
2. **Distances on the same states** (the paper's, dtc: image MSE 0.01; feature MSE Auto 7.53,
   RESNet 0.52, CNNrdm 0.04, VRBFN 0.003): two engines, one per resolution, are seeded alike
   and given the same actions (the trained agent's greedy choice on the 160 x 120 frame), and
   their game variables (position, angle, health, kills) are checked equal at every step, so
   the ``--frames`` pairs show the same game states. Image MSE on the [0, 1] scale of the
   resized frames; feature MSE of the heads' input (the extractor's output).

Writes ``study_resize.json`` into the run directory.
"""

from __future__ import annotations

import sys

import numpy as np

from experiments.studies import common as _study_cli
from experiments.studies.sparsity import heads_input
from vrbfn_jax import config as C
from vrbfn_jax import evaluate
from vrbfn_jax import evaluate as E

TRAINED, LARGER = "160x120", "320x240"
PAIRS_BRANCH = 5
CHECKED = ("POSITION_X", "POSITION_Y", "ANGLE", "HEALTH", "KILLCOUNT")


class NotTheSameStates(RuntimeError):
    """The two engines parted: the pairs would not show the same game states."""


def paired_frames(cfg: C.TrainConfig, run: E.Trained, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(uint8[n, H, W, C] at 160 x 120, the same states at 320 x 240)``."""
    import vizdoom as vzd

    import vrbfn_jax.envs as envs

    kwargs = run.plan.env_kwargs
    pair = [envs.make(cfg.env, **kwargs, render_resolution=r).unwrapped for r in (TRAINED, LARGER)]
    seed = int(
        np.random.default_rng([cfg.seed, evaluate.EVAL_BRANCH, PAIRS_BRANCH]).integers(2**31)
    )
    vars_ = [getattr(vzd.GameVariable, v) for v in CHECKED]
    lo, hi = [], []
    try:
        obs = [e.reset(seed=seed)[0] for e in pair]
        while len(lo) < n:
            lo.append(obs[0])
            hi.append(obs[1])
            greedy = run.agent.acting.greedy_step(run.state, run.fixed, obs[0][None])
            action = int(np.asarray(greedy)[0])
            steps = [e.step(action) for e in pair]
            state = [[e._game.get_game_variable(v) for v in vars_] for e in pair]
            if state[0] != state[1] or steps[0][1:4] != steps[1][1:4]:
                raise NotTheSameStates(f"the engines parted after {len(lo)} steps: {state}")
            obs = [s[0] for s in steps]
            if steps[0][2] or steps[0][3]:
                obs = [e.reset()[0] for e in pair]
    finally:
        for e in pair:
            e.close()
    return np.stack(lo), np.stack(hi)


def study(cfg: C.TrainConfig, n_frames: int, log=print) -> dict:
    if cfg.env not in ("dtc", "hgs", "mwh"):
        raise C.ConfigError("the resize study renders ViZDoom at two resolutions: dtc, hgs, mwh")
    run = E.load_trained(cfg)
    evals = {}
    for res in (TRAINED, LARGER):
        plan = C.resolve(cfg, {**run.plan.env_kwargs, "render_resolution": res})
        evals[res] = evaluate.run_eval(plan, run.agent.acting, run.state, run.fixed, run.key)
        log(f"rendered at {res}: {evaluate.format_eval(evals[res])}")
    lo, hi = paired_frames(cfg, run, n_frames)
    image_mse = float(np.mean((lo / 255.0 - hi / 255.0) ** 2))
    f_lo, f_hi = heads_input(run, run.fixed, lo), heads_input(run, run.fixed, hi)
    feature_mse = float(np.mean((f_lo - f_hi) ** 2))
    log(f"{n_frames} paired states: image MSE {image_mse:.5f}, feature MSE {feature_mse:.5f}")
    return {
        "resolutions": [TRAINED, LARGER],
        "episodes": cfg.eval_episodes,
        "evals": evals,
        "pairs": n_frames,
        "pairs_checked": list(CHECKED),
        "image_mse": image_mse,
        "feature_mse": feature_mse,
        "feature_scale": float(np.mean(f_lo**2)),
    }


def _flags(ap) -> None:
    ap.add_argument("--frames", type=int, default=1000)


def _study(cfg: C.TrainConfig, args, log) -> dict:
    if args.frames < 1 or cfg.eval_episodes < 1:
        raise C.ConfigError("the resize study needs --frames >= 1 and --eval-episodes >= 1")
    return study(cfg, args.frames, log)


def main(argv=None) -> int:
    return _study_cli.main(argv, "resize", __doc__, _flags, _study)


if __name__ == "__main__":
    sys.exit(main())
