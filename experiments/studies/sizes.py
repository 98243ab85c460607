"""Larger inputs without retraining (paper, section 7, Table 4): a trained vrbfn or resnet run
tested on 128 x 128 and 256 x 256 frames.

    python -m experiments.studies.sizes --env hgs --seed 0 [--method vrbfn] [-- --sizes 128 256]

Takes ``experiments.train``'s flags (they locate the run and must match its config). Only the
extractors whose output does not depend on the frame size can take another: VRBFN, whose fields
live on the unit square (the run's own fields, their masks recomputed at the new size; learned
fields recompute theirs at every call), and RESNet (global average pooling). Each size is
rendered large enough for it (ViZDoom: 320 x 240 up to 128, 640 x 480 above; PyBullet renders
at the size itself) and tested on
``--eval-episodes`` episodes (the eval seeds, the run's eval policy), beside the run's own size.
Writes ``study_sizes.json`` into the run directory.
"""

from __future__ import annotations

import sys

from experiments.studies import common as _study_cli
from vrbfn_jax import config as C
from vrbfn_jax import evaluate, extract
from vrbfn_jax import evaluate as E
from vrbfn_jax.evaluate import format_eval

SIZES = (128, 256)
SIZE_FREE = ("vrbfn", "vrbfn_learned", "resnet")


def render_for(run: E.Trained, size: int) -> dict:
    """The env's kwargs for ``size`` x ``size`` frames from a render large enough for them."""
    cfg = run.plan.cfg
    kwargs = {**run.plan.env_kwargs, "obs_size": size}
    if cfg.env in ("dtc", "hgs", "mwh"):
        kwargs["render_resolution"] = (
            "160x120" if size <= 64 else "320x240" if size <= 128 else "640x480"
        )
    return kwargs


def fixed_at(run: E.Trained, method: str, size: int) -> dict:
    """The run's frozen extractor for ``size`` x ``size`` frames."""
    if method == "vrbfn":
        rbf = run.fixed["rbf"]
        return {"rbf": rbf, "masks": extract.masks(rbf, size, size)}
    return run.fixed  # resnet: the same weights at any size; vrbfn_learned: masks per call


def study(cfg: C.TrainConfig, sizes, log=print) -> dict:
    if cfg.method not in SIZE_FREE:
        raise C.ConfigError(
            f"larger inputs need an extractor whose output does not depend on the frame size "
            f"({', '.join(SIZE_FREE)}), not {cfg.method}"
        )
    run = E.load_trained(cfg)
    out = []
    for size in (cfg.obs_size, *sizes):
        kwargs = render_for(run, size) if size != cfg.obs_size else run.plan.env_kwargs
        plan, fixed = C.resolve(cfg, kwargs), fixed_at(run, cfg.method, size)
        ev = evaluate.run_eval(plan, run.agent.acting, run.state, fixed, run.key)
        log(f"{size} x {size} ({kwargs.get('render_resolution', 'native')}): {format_eval(ev)}")
        out.append({"size": size, "render": kwargs.get("render_resolution"), "eval": ev})
    return {"trained_size": cfg.obs_size, "episodes": cfg.eval_episodes, "sizes": out}


def _flags(ap) -> None:
    ap.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))


def _study(cfg: C.TrainConfig, args, log) -> dict:
    if any(s < 8 for s in args.sizes) or cfg.eval_episodes < 1:
        raise C.ConfigError("the sizes study needs --sizes >= 8 and --eval-episodes >= 1")
    return study(cfg, tuple(args.sizes), log)


def main(argv=None) -> int:
    return _study_cli.main(argv, "sizes", __doc__, _flags, _study)


if __name__ == "__main__":
    sys.exit(main())
