"""Sparsity and pruning of a trained run (paper, section 7, Table 5), without retraining it.

    python -m experiments.studies.sparsity --env hgs --seed 0 [--method vrbfn] \\
        [--eval-episodes 1000]

Takes ``experiments.train``'s flags (they locate the run and must match its config), plus
``--frames`` and ``--taus`` after ``--``::

    python -m experiments.studies.sparsity --env hgs --seed 0 -- --frames 1000 --taus 0.01 0.1 0.2

1. **Frames**: ``--frames`` frames from test-seed episodes (``SeedSequence([seed, 1, 3])``,
   never a training seed) with uniform random actions; on reach with the trained greedy
   policy, as the paper (random actions hardly ever show the arm).
2. **Inactive share**: an input of the heads is inactive at tau when its largest value over
   those frames is below tau. For the random extractors (vrbfn, cnn_rdm) the share is given for
   the run's extractor and for the extractors of seeds 0 to 4 (the paper's mean +- std over 5
   seeds); the trained or pre-trained ones have only the run's.
3. **Pruning**: the run's agent with the inactive inputs' connections removed (their rows of the
   actor's and critic's first layers set to zero), tested on ``--eval-episodes`` episodes of
   the run's eval policy for each tau.

Writes ``study_sparsity.json`` into the run directory (with the command, commit and date).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax.numpy as jnp
import numpy as np

from experiments.studies import common as _study_cli
from vrbfn_jax import agent as A
from vrbfn_jax import config as C
from vrbfn_jax import dark, evaluate
from vrbfn_jax import evaluate as E

TAUS = (0.01, 0.1, 0.2)
EXTRACTOR_SEEDS = (0, 1, 2, 3, 4)
RANDOM_EXTRACTORS = ("vrbfn", "cnn_rdm")
FRAMES_BRANCH = 3  # under the eval branch: SeedSequence([seed, 1, 3])


def gather_frames(cfg: C.TrainConfig, run: E.Trained, n: int) -> np.ndarray:
    """``uint8[n, H, W, C]``: frames of test-seed episodes, random actions (reach: greedy)."""
    seq = [cfg.seed, evaluate.EVAL_BRANCH, FRAMES_BRANCH]
    act = None
    if cfg.env == "reach":
        act = lambda obs: np.asarray(run.agent.acting.greedy_step(run.state, run.fixed, obs))  # noqa: E731
    return dark.random_frames(run.plan, seq, n, np.random.default_rng(seq), act)


def heads_input(run: E.Trained, fixed: dict, frames: np.ndarray, batch: int = 200) -> np.ndarray:
    """``float32[n, F]``: what the heads read for each frame, with extractor params ``fixed``."""
    step = run.agent.acting.heads_input
    chunks = [frames[i : i + batch] for i in range(0, len(frames), batch)]
    return np.concatenate([np.asarray(step(run.state, fixed, jnp.asarray(c))) for c in chunks])


def inactive(x: np.ndarray, tau: float) -> np.ndarray:
    """``bool[F]``: the inputs whose largest value over the frames ``x[n, F]`` is below tau."""
    return x.max(axis=0) < tau


def prune(state, dead: np.ndarray):
    """``state`` with the rows of the actor's and critic's first layers for ``dead`` inputs
    set to zero: those inputs no longer reach either head (a kept agent has no critic)."""
    keep = jnp.asarray(~dead, jnp.float32)[:, None]

    def cut(params):
        inner = dict(params["params"])
        first = dict(inner["Dense_0"])
        first["kernel"] = first["kernel"] * keep
        inner["Dense_0"] = first
        return {**params, "params": inner}

    p = state.params
    critic = cut(p.critic) if p.critic else p.critic
    return state.replace(params=p.replace(actor=cut(p.actor), critic=critic))


def extractor(cfg: C.TrainConfig, run: E.Trained, seed: int, obs_shape) -> dict:
    """The frozen extractor that ``agent.build`` draws for PPO seed ``seed``, as drawn: the
    share of a random draw, whatever the run pruned or redrew."""
    as_drawn = dataclasses.replace(cfg.vrbfn, prune=0.0, regenerate=0.0)
    method = A.make_method(dataclasses.replace(cfg, vrbfn=as_drawn))
    return method.init(A.keys(seed)[0], obs_shape).fixed


def study(cfg: C.TrainConfig, n_frames: int, taus, log=print) -> dict:
    run = E.load_trained(cfg)
    t0 = time.perf_counter()
    log(f"{run.path}: {n_frames} frames ...")
    frames = gather_frames(cfg, run, n_frames)
    x = heads_input(run, run.fixed, frames)
    shares = {"run": [float(inactive(x, t).mean()) for t in taus]}
    if cfg.method in RANDOM_EXTRACTORS:
        per_seed = []
        for s in EXTRACTOR_SEEDS:
            xs = heads_input(run, extractor(cfg, run, s, frames.shape[1:]), frames)
            per_seed.append([float(inactive(xs, t).mean()) for t in taus])
        arr = np.asarray(per_seed)
        shares |= {
            "extractor_seeds": list(EXTRACTOR_SEEDS),
            "per_seed": per_seed,
            "mean": arr.mean(axis=0).tolist(),
            "std": arr.std(axis=0).tolist(),
        }
    pruned = []
    for t in taus:
        dead = inactive(x, t)
        log(f"tau {t}: {dead.mean():.1%} of {dead.size} inputs inactive; testing the pruned agent")
        cut = prune(run.state, dead)
        ev = evaluate.run_eval(run.plan, run.agent.acting, cut, run.fixed, run.key)
        log(f"  {evaluate.format_eval(ev)}")
        pruned.append({"tau": t, "inactive": int(dead.sum()), "eval": ev})
    return {
        "frames": n_frames,
        "frames_seeds": f"SeedSequence([{cfg.seed}, {evaluate.EVAL_BRANCH}, {FRAMES_BRANCH}])",
        "frames_policy": "greedy (trained)" if cfg.env == "reach" else "uniform random",
        "taus": list(taus),
        "inputs": int(x.shape[1]),
        "inactive_share": shares,
        "pruned": pruned,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def _flags(ap) -> None:
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--taus", type=float, nargs="+", default=list(TAUS))


def _study(cfg: C.TrainConfig, args, log) -> dict:
    if args.frames < 1 or any(t < 0 for t in args.taus):
        raise C.ConfigError(
            f"--frames must be >= 1 and --taus >= 0, got {args.frames}, {args.taus}"
        )
    return study(cfg, args.frames, tuple(args.taus), log)


def main(argv=None) -> int:
    return _study_cli.main(argv, "sparsity", __doc__, _flags, _study)


if __name__ == "__main__":
    sys.exit(main())
