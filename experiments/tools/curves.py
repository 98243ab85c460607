"""Training curves of run directories, side by side: for choosing a setting without test episodes.

    python -m experiments.tools.curves RUNS --out results/learned/lr_choice [--tail 0.25]

For every run directory under RUNS (``<env>/<method>[-<label>]/seed<k>/`` with a metrics.csv)
it gives the mean over the last ``--tail`` share of its updates of the training episodes'
native and paper returns (``metrics.csv``: the rollouts' own episodes, never a test episode),
and draws the curves (``curves.png``, a running mean over 5 % of the updates); for a run whose
fields moved (``fields.npz``), how far and how many ended on the image's border. Writes
``curves.json`` with its record into ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from vrbfn_jax import record, rundir


def _series(rows: list[dict], key: str) -> np.ndarray:
    return np.array([float(r[key]) if r[key] not in ("", "nan") else np.nan for r in rows])


def summary(path: Path, tail: float) -> dict:
    """The last ``tail`` share of one run's updates: mean training returns, and its settings."""
    rows = rundir.read_metrics(path)
    cfg = rundir.read_config(path)
    k = max(1, int(round(len(rows) * tail)))
    out = {
        "run": "/".join(path.parts[-3:]),
        "updates": len(rows),
        "env_steps": int(rows[-1]["env_steps"]) if rows else 0,
        "tail_updates": k,
        "config": {"method": cfg["method"], "label": cfg.get("label", ""), "vrbfn": cfg["vrbfn"]},
    }
    for key in ("native_return_mean", "return_mean"):
        tail = _series(rows[-k:], key)
        ok = tail[np.isfinite(tail)]
        out[f"tail_{key}"] = round(float(ok.mean()), 4) if ok.size else None  # no episode ended
    snaps = rundir.read_fields(path)
    if len(snaps) > 1:
        out["fields"] = _fields_moved(snaps[min(snaps)], snaps[max(snaps)], cfg["obs_size"])
    return out


def _fields_moved(first, last, size: int) -> dict:
    """How the fields ended against how they were drawn: the median distance a centre moved
    (pixels), and how many fields end with a centre on the image's border (within 1e-6 of 0
    or 1 in either coordinate, where a clamped centre stops)."""
    a, b = np.asarray(first.mu_xy), np.asarray(last.mu_xy)
    border = ((b <= 1e-6) | (b >= 1 - 1e-6)).any(axis=1)
    return {
        "count": int(len(b)),
        "median_centre_move_px": round(float(np.median(np.hypot(*((b - a) * size).T))), 3),
        "on_border_at_end": int(border.sum()),
        "median_width_ratio": round(float(np.median(last.sigma_xy / first.sigma_xy)), 4),
    }


def plot(paths: list[Path], out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for p in paths:
        rows = rundir.read_metrics(p)
        x, y = _series(rows, "env_steps"), _series(rows, "native_return_mean")
        ok = np.isfinite(y)
        k = max(1, len(rows) // 20)
        if ok.sum() > k:
            smooth = np.convolve(y[ok], np.ones(k) / k, mode="valid")
            ax.plot(x[ok][k - 1 :], smooth, label="/".join(p.parts[-2:]))
    ax.set_xlabel("env steps")
    ax.set_ylabel("training episodes' native return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=110)
    plt.close(fig)
    return out / "curves.png"


def main(argv=None) -> int:
    stamp = record.begin()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tail", type=float, default=0.25, help="share of the last updates")
    args = ap.parse_args(argv)
    if not 0 < args.tail <= 1:
        print(f"--tail {args.tail}: a share of the updates, in (0, 1]", file=sys.stderr)
        return 2
    paths = sorted(p.parent for p in args.runs.glob("*/*/seed*/metrics.csv"))
    if not paths:
        print(f"no run directory with a metrics.csv under {args.runs}", file=sys.stderr)
        return 2
    runs = [summary(p, args.tail) for p in paths]
    args.out.mkdir(parents=True, exist_ok=True)
    plot(paths, args.out)
    for r in runs:
        print(
            f"{r['run']:<40} last {r['tail_updates']} of {r['updates']} updates: "
            f"native {r['tail_native_return_mean']}, paper {r['tail_return_mean']}"
        )
    body = {"tail": args.tail, "runs": runs}
    print(f"wrote {record.write_json(args.out / 'curves.json', body, stamp)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
