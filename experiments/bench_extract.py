"""Benchmark of the VRBFN extractor against Eq. 2 done directly and against a plain GEMM.

The GEMM ``(2*C*B, H*W) @ (H*W, N)`` has the FLOP count of the fast path, timed in the same
process: it is the roofline of this machine. Writes ``results/bench_extract.json``.

    python -m experiments.bench_extract [--batch 256] [--ref-batch 16]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments._bench import time_call, time_interleaved, write_result
from vrbfn_jax import extract as E


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--ref-batch", type=int, default=16, help="the slow reference runs smaller")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--fields", type=int, default=334)
    ap.add_argument("--reps", type=int, default=30)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()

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
    fast = time_interleaved(
        {
            "extract": lambda: E.extract(params, m, imgs),
            "extract_pruned": lambda: E.extract(p_half, m_half, imgs),
            "gemm": lambda: gemm(a, g),
        },
        reps=args.reps,
    )
    t_fast, t_gemm = fast["extract"], fast["gemm"]
    t_ref = time_call(lambda: E.extract_reference(params, m, ref_imgs), reps=max(3, args.reps // 3))

    fps = {
        "extract": b / t_fast,
        "extract_reference": args.ref_batch / t_ref,
        "extract_pruned": b / fast["extract_pruned"],
        "gemm_roofline": b / t_gemm,
    }
    figures = {
        "settings": {
            "batch": b,
            "ref_batch": args.ref_batch,
            "size": hw,
            "fields": args.fields,
            "pruned_fields": len(kept),
        },
        "frames_per_s": {k: round(v, 1) for k, v in fps.items()},
        "ratio_extract_to_gemm": round(fps["extract"] / fps["gemm_roofline"], 3),
        "ratio_extract_to_reference": round(fps["extract"] / fps["extract_reference"], 1),
        "ratio_pruned_to_full": round(fps["extract_pruned"] / fps["extract"], 2),
        "targets": {"extract_to_gemm": ">= 0.8", "extract_to_reference": ">= 20"},
    }
    print(f"VRBFN extraction, {hw}x{hw}x{c}, {args.fields} fields, batch {b} ({jax.devices()[0]})")
    print(f"  {'path':<20}{'frames/s':>12}")
    for k, v in fps.items():
        print(f"  {k:<20}{v:>12.0f}")
    print(f"  extract / GEMM      {figures['ratio_extract_to_gemm']:>12.3f}   (target >= 0.8)")
    print(f"  extract / reference {figures['ratio_extract_to_reference']:>12.1f}   (target >= 20)")
    print(f"  pruned / full       {figures['ratio_pruned_to_full']:>12.2f}   (half the fields)")
    path = write_result(
        "bench_extract",
        figures,
        "python -m experiments.bench_extract",
        time.perf_counter() - t_start,
    )
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
