"""Benchmark of every method's training pipeline on hgs, as a ratio to vrbfn in the same run.

Each method of ``make exp`` (not ``random``, which does not train), and vrbfn with its fields
pruned at tau 0.01 (``vrbfn-prune0.01``), is trained for a fixed number of steps in a scratch
run directory, in the trainer's default mode, the methods alternated round by round so that
this shared machine's drift falls on all of them alike. From the metrics
it reports end-to-end env-steps/s, the ratio to vrbfn, and the time split (simulation, acting,
learning). Writes ``results/bench_methods.json``.

Speed does not depend on the values of frozen weights, so ``auto`` uses a tiny pretraining
(a few thousand frames, one epoch, outside the timed loop) and ``resnet`` random weights with
torchvision's names and shapes: the same code paths as real runs, with none of their cost.

    python -m experiments.bench.methods [--steps 51200] [--rounds 1] [--methods vrbfn cnn ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from experiments.bench.common import write_result
from experiments.bench.train import _combine, _run
from vrbfn_jax import config as C
from vrbfn_jax import resnet

TARGETS = {"frozen": 0.5, "cnn": 0.4}  # the floors, as ratios to vrbfn
# Floors of single rows: learned fields (extracted forward and backward in every minibatch),
# and fixed ones pruned at tau 0.01 before training (fewer fields, smaller heads).
ROW_TARGETS = {"vrbfn_learned": 0.2, "vrbfn-prune0.01": 1.15}
# Variants of a method, benchmarked as rows of their own: ``method-label`` -> its settings.
VARIANTS = {"vrbfn-prune0.01": {"vrbfn.prune": 0.01}}


def random_resnet_weights(path: Path, seed: int = 0) -> Path:
    """Writes a torchvision-named resnet18 state dict of random values as ``.safetensors``."""
    from safetensors.numpy import save_file

    rng = np.random.default_rng(seed)
    state: dict[str, np.ndarray] = {}

    def conv(name, o, i, k):
        state[f"{name}.weight"] = rng.normal(0, np.sqrt(2 / (i * k * k)), (o, i, k, k))

    def bn(name, c):
        state[f"{name}.weight"] = rng.uniform(0.5, 1.5, c)
        state[f"{name}.bias"] = rng.uniform(-0.2, 0.2, c)
        state[f"{name}.running_mean"] = rng.uniform(-0.2, 0.2, c)
        state[f"{name}.running_var"] = rng.uniform(0.5, 1.5, c)

    conv("conv1", 64, 3, 7)
    bn("bn1", 64)
    c_in = 64
    for layer, c in zip(resnet.LAYERS, (64, 128, 256, 512), strict=True):
        for b in range(resnet.BLOCKS):
            name = f"{layer}.{b}"
            conv(f"{name}.conv1", c, c_in, 3)
            bn(f"{name}.bn1", c)
            conv(f"{name}.conv2", c, c, 3)
            bn(f"{name}.bn2", c)
            if b == 0 and c != c_in:
                conv(f"{name}.downsample.0", c, c_in, 1)
                bn(f"{name}.downsample.1", c)
            c_in = c
    save_file({k: v.astype(np.float32) for k, v in state.items()}, str(path))
    return path


def method_config(row: str, env: str, steps: int, scratch: Path) -> C.TrainConfig:
    """The config of a row: a method, or a variant of one (:data:`VARIANTS`)."""
    method, _, label = row.partition("-")
    cfg = dataclasses.replace(C.defaults(method), env=env, steps=steps, eval_episodes=0)
    for dotted, value in VARIANTS.get(row, {}).items():
        section, field = dotted.split(".")
        part = dataclasses.replace(getattr(cfg, section), **{field: value})
        cfg = dataclasses.replace(cfg, label=label, **{section: part})
    if method == "auto":
        # Made in each run's scratch runs directory, before the timed loop.
        auto = dataclasses.replace(cfg.auto, frames=4096, epochs=1)
        cfg = dataclasses.replace(cfg, auto=auto)
    if method == "resnet":
        weights = random_resnet_weights(scratch / "resnet18_random.safetensors")
        cfg = dataclasses.replace(cfg, resnet=C.ResNetConfig(weights=str(weights)))
    return cfg


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=51_200, help="steps per run")
    ap.add_argument("--env", default="hgs")
    ap.add_argument("--rounds", type=int, default=1, help="alternations of the methods")
    ap.add_argument(
        "--methods",
        nargs="+",
        default=[m for m in C.METHODS if m != "random"] + list(VARIANTS),
        choices=[m for m in C.METHODS if m != "random"] + list(VARIANTS),
        help="vrbfn is always included: it is the baseline",
    )
    args = ap.parse_args(argv)
    names = ["vrbfn", *[m for m in args.methods if m != "vrbfn"]]
    scratch = Path(tempfile.mkdtemp(prefix="bench_methods_"))
    cfgs = {m: method_config(m, args.env, args.steps, scratch) for m in names}
    timed: dict[str, list] = {m: [] for m in names}
    for _ in range(args.rounds):
        for m in names:
            timed[m].append(_run(cfgs[m]))
    per = {}
    for m in names:
        r = _combine(timed[m])
        per[m] = {
            "end_to_end_steps_per_s": round(r["steps"] / r["loop_s"], 1),
            "time_share": {
                "simulation": round(r["sim"] / r["loop_s"], 3),
                "acting": round(r["act"] / r["loop_s"], 3),
                "learning": round(r["learn"] / r["loop_s"], 3),
            },
            "ppo": {
                "epochs": cfgs[m].ppo.epochs,
                "num_minibatches": cfgs[m].ppo.num_minibatches,
            },
        }
    base = per["vrbfn"]["end_to_end_steps_per_s"]
    print(
        f"training pipeline per method on {args.env}, {cfgs['vrbfn'].num_envs} envs, "
        f"{args.rounds} x {args.steps:,} steps each"
    )
    print(f"  {'method':<15} {'steps/s':>8} {'x vrbfn':>8} {'target':>7}   sim / act / learn")
    for m, f in per.items():
        f["ratio_to_vrbfn"] = round(f["end_to_end_steps_per_s"] / base, 3)
        floor = ROW_TARGETS.get(m, TARGETS["cnn"] if m in C.TRAINABLE else TARGETS["frozen"])
        f["target_ratio"] = None if m == "vrbfn" else floor
        ts = f["time_share"]
        print(
            f"  {m:<15} {f['end_to_end_steps_per_s']:8.0f} {f['ratio_to_vrbfn']:8.3f} "
            f"{'' if m == 'vrbfn' else f'>= {floor}':>7}   "
            f"{100 * ts['simulation']:.0f} / {100 * ts['acting']:.0f} / "
            f"{100 * ts['learning']:.0f} %"
        )
    figures = {
        "settings": {
            "env": args.env,
            "steps": args.steps,
            "rounds": args.rounds,
            "num_envs": cfgs["vrbfn"].num_envs,
            "num_workers": C.resolve(cfgs["vrbfn"]).num_workers,
            "rollout_steps": cfgs["vrbfn"].rollout_steps,
            "weights": "auto: a 4096-frame, 1-epoch pretraining; resnet: random values "
            "(speed does not depend on them)",
        },
        "methods": per,
    }
    path = write_result(
        "bench_methods",
        figures,
        f"python -m experiments.bench.methods --steps {args.steps} --rounds {args.rounds} "
        f"--methods {' '.join(names)}",
    )
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
