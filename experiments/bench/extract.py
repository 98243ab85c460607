"""Benchmark of the VRBFN extractor against Eq. 2 done directly and against a plain GEMM.

The GEMM ``(2*C*B, H*W) @ (H*W, N)`` has the FLOP count of the fast path, timed in the same
process: it is the roofline of this machine. The tiled path (``extract_tiled``, ``vrbfn.tile``)
is timed beside it, against a GEMM of its own FLOP count (its padded share of H*W), and at the
acting batches of training (``--acting-batches``), on all cores and on one core (a child process
pinned to one CPU, as an actor is). Writes ``results/bench_extract.json``.

    python -m experiments.bench.extract [--batch 256] [--ref-batch 16] [--tile 8]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import time_call, time_interleaved, write_result
from vrbfn_jax import extract as E


def _acting(batches, hw, fields, tile, reps) -> dict:
    """frames/s of both paths at each batch: ``{batch: {"extract": .., "extract_tiled": ..}}``."""
    params = E.init(jax.random.key(0), num_fields=fields, channels=3)
    m = E.masks(params, hw, hw)
    tl = E.tiles(params, m, hw, hw, tile)
    rng = np.random.default_rng(1)
    out = {}
    for b in batches:
        imgs = rng.integers(0, 256, (b, hw, hw, 3), dtype=np.uint8)
        t = time_interleaved(
            {
                "extract": lambda imgs=imgs: E.extract(params, m, imgs),
                "extract_tiled": lambda imgs=imgs: E.extract_tiled(params, tl, imgs),
            },
            reps=reps,
        )
        out[str(b)] = {k: round(b / v, 1) for k, v in t.items()}
    return out


def _one_core(args) -> dict:
    """:func:`_acting` in a child process pinned to one CPU before its JAX starts."""
    cmd = [sys.executable, "-m", "experiments.bench.extract", "--one-core-child"]
    cmd += ["--size", str(args.size), "--fields", str(args.fields), "--tile", str(args.tile)]
    cmd += ["--acting-batches", *map(str, args.acting_batches), "--reps", str(args.reps * 10)]
    root = str(Path(__file__).resolve().parents[2])
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=root)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--ref-batch", type=int, default=16, help="the slow reference runs smaller")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--fields", type=int, default=334)
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--tile", type=int, default=8, help="the tiled path's tile side")
    ap.add_argument("--acting-batches", type=int, nargs="+", default=[4, 8])
    ap.add_argument("--one-core-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one_core_child:
        # Before this process's first JAX call: XLA's thread pool gets the one CPU.
        os.sched_setaffinity(0, [min(os.sched_getaffinity(0))])
        acting = _acting(args.acting_batches, args.size, args.fields, args.tile, args.reps)
        print(json.dumps(acting))
        return acting

    b, hw, c = args.batch, args.size, 3
    params = E.init(jax.random.key(0), num_fields=args.fields, channels=c)
    m = E.masks(params, hw, hw)
    rng = np.random.default_rng(0)
    imgs = jnp.asarray(rng.integers(0, 256, (b, hw, hw, c), dtype=np.uint8))
    ref_imgs = imgs[: args.ref_batch]

    a = jnp.asarray(rng.random((2 * c * b, hw * hw), dtype=np.float32))
    g = jnp.asarray(rng.random((hw * hw, args.fields), dtype=np.float32))
    gemm = jax.jit(lambda x, y: jnp.dot(x, y, precision=jax.lax.Precision.HIGHEST))
    # The pruned extractor of Table 5 at the paper's hgs share for tau 0.1 (52 % of the inputs
    # inactive): every other field kept, so that its cost is what matters, not which fields.
    kept = np.arange(0, args.fields, 2)
    p_half, m_half = E.select(params, m, kept)
    tl = E.tiles(params, m, hw, hw, args.tile)
    # The tiled path's products, padding included, as a share of the dense path's.
    share = sum(gr.weights.shape[0] * gr.weights.shape[2] for gr in tl.groups)
    share /= tl.num_tiles * args.fields
    k_tiled = round(share * hw * hw)
    fast = time_interleaved(
        {
            "extract": lambda: E.extract(params, m, imgs),
            "extract_pruned": lambda: E.extract(p_half, m_half, imgs),
            "extract_tiled": lambda: E.extract_tiled(params, tl, imgs),
            "gemm": lambda: gemm(a, g),
            "gemm_tiled_flops": lambda: gemm(a[:, :k_tiled], g[:k_tiled]),
        },
        reps=args.reps,
    )
    t_fast, t_gemm = fast["extract"], fast["gemm"]
    t_ref = time_call(lambda: E.extract_reference(params, m, ref_imgs), reps=max(3, args.reps // 3))

    fps = {
        "extract": b / t_fast,
        "extract_reference": args.ref_batch / t_ref,
        "extract_pruned": b / fast["extract_pruned"],
        "extract_tiled": b / fast["extract_tiled"],
        "gemm_roofline": b / t_gemm,
        "gemm_tiled_flops": b / fast["gemm_tiled_flops"],
    }
    acting = {
        "all_cores": _acting(args.acting_batches, hw, args.fields, args.tile, args.reps * 10),
        "one_core": _one_core(args),
    }
    figures = {
        "settings": {
            "batch": b,
            "ref_batch": args.ref_batch,
            "size": hw,
            "fields": args.fields,
            "pruned_fields": len(kept),
            "tile": args.tile,
            "tiled_share_of_products": round(share, 3),
        },
        "frames_per_s": {k: round(v, 1) for k, v in fps.items()},
        "ratio_extract_to_gemm": round(fps["extract"] / fps["gemm_roofline"], 3),
        "ratio_extract_to_reference": round(fps["extract"] / fps["extract_reference"], 1),
        "ratio_pruned_to_full": round(fps["extract_pruned"] / fps["extract"], 2),
        "ratio_tiled_to_dense": round(fps["extract_tiled"] / fps["extract"], 2),
        "ratio_tiled_to_its_gemm": round(fps["extract_tiled"] / fps["gemm_tiled_flops"], 3),
        "acting_frames_per_s": acting,
        "acting_ratio_tiled_to_dense": {
            where: {b: round(v["extract_tiled"] / v["extract"], 2) for b, v in per.items()}
            for where, per in acting.items()
        },
        "targets": {"extract_to_gemm": ">= 0.8", "extract_to_reference": ">= 20"},
    }
    print(f"VRBFN extraction, {hw}x{hw}x{c}, {args.fields} fields, batch {b} ({jax.devices()[0]})")
    print(f"  {'path':<20}{'frames/s':>12}")
    for k, v in fps.items():
        print(f"  {k:<20}{v:>12.0f}")
    print(f"  extract / GEMM      {figures['ratio_extract_to_gemm']:>12.3f}   (target >= 0.8)")
    print(f"  extract / reference {figures['ratio_extract_to_reference']:>12.1f}   (target >= 20)")
    print(f"  pruned / full       {figures['ratio_pruned_to_full']:>12.2f}   (half the fields)")
    print(
        f"  tiled / dense       {figures['ratio_tiled_to_dense']:>12.2f}   (tile {args.tile}: "
        f"{share:.0%} of the products); tiled / its GEMM {figures['ratio_tiled_to_its_gemm']:.3f}"
    )
    for where, per in figures["acting_ratio_tiled_to_dense"].items():
        for bb, r in per.items():
            d = acting[where][bb]["extract"]
            print(f"  acting batch {bb:>3}, {where:<9}: dense {d:>8.0f} frames/s, tiled x{r:.2f}")
    path = write_result("bench_extract", figures, "python -m experiments.bench.extract")
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
