"""Figures from run directories: the paper's training curves (Figures 9 and 10) and the noise
curves of ``study_noise``, drawn from the same ``Run``s as the tables (``experiments/tables.py``).

Training curves: per task, one line per method: the mean over seeds of the training episodes'
native return (``metrics.csv``, smoothed over 5 rows) in bold, the spread of the seeds (min to
max) shaded. Where a task has VRBFN variants, they are drawn in a panel of their own against
the fixed VRBFN (:func:`panels`), so that no panel carries more than about six curves.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from experiments.reports import stats, tables

# Every method and every variant its own colour and line style, the same in every figure: the
# paper's methods solid, in matplotlib's tab10 (in the paper's order); ours beyond the paper, and
# each labelled variant, a colour of its own with a dashed, dash-dotted or dotted line.
STYLES = {
    **{
        m: (c, "-")
        for m, c in zip(tables.METHODS, ("C1", "C0", "C2", "C3", "C4", "C5", "C7"), strict=True)
    },
    "vrbfn_learned": ("C6", "-"),
    "vrbfn-prune0.01": ("C8", "--"),
    "vrbfn-regenerate0.01": ("C9", "-."),
    "vrbfn-trainable_ppo": ("k", ":"),
    "cnn-frozen_ppo": ("C1", ":"),
}
# A variant not named above: the first pair here that no named row and no earlier variant holds.
SPARE = tuple((c, ls) for ls in ("--", "-.", ":") for c in ("C0", "C2", "C3", "C4", "C5", "C6"))
COLORS = {m: c for m, (c, _) in STYLES.items()}


def style(row: str, taken: dict | None = None) -> dict:
    """``row``'s colour and line style: ``STYLES``', else a spare pair (``taken`` remembers
    which variant got which, so that one figure never draws two rows alike)."""
    if row not in STYLES:
        taken = {} if taken is None else taken
        if row not in taken:
            used = {*STYLES.values(), *taken.values()}
            taken[row] = next(p for p in SPARE if p not in used)
        color, ls = taken[row]
    else:
        color, ls = STYLES[row]
    return {"color": color, "ls": ls}


def variant_of_vrbfn(row: str) -> bool:
    """Ours beyond the paper, drawn against the fixed VRBFN: its labelled variants, and the
    learned fields with theirs."""
    method, _, label = row.partition("-")
    return method == "vrbfn_learned" or (method == "vrbfn" and bool(label))


def panels(rows) -> list[tuple[str, list[str]]]:
    """The rows of a figure split for reading: the paper's methods (with a variant of one of
    them beside it), then, where there are any, the VRBFN variants beside the fixed VRBFN."""
    rows = list(rows)
    paper = [r for r in rows if not variant_of_vrbfn(r)]
    ours = [r for r in rows if variant_of_vrbfn(r)]
    if not ours:
        return [("the paper's methods", paper)]
    return [("the paper's methods", paper), ("VRBFN variants", ["vrbfn", *ours])]


def _curve(run: tables.Run) -> tuple[np.ndarray, np.ndarray] | None:
    f = run.path / "metrics.csv"
    if not f.exists():
        return None
    rows = list(csv.DictReader(f.open()))
    x = np.array([float(r["env_steps"]) for r in rows])
    y = np.array([float(r["native_return_mean"]) for r in rows])
    ok = np.isfinite(y)
    if ok.sum() < 2:
        return None
    y = np.interp(x, x[ok], y[ok])
    k = min(5, len(y))
    smooth = np.convolve(np.pad(y, (k - 1, 0), mode="edge"), np.ones(k) / k, mode="valid")
    return x, smooth


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mean_curve(runs: list[tables.Run], env: str, row: str):
    """``(x, seeds' curves [S, n])`` of ``row`` on ``env``, or None if no run has a curve."""
    curves = [c for r in runs if (r.env, r.row) == (env, row) and (c := _curve(r))]
    if not curves:
        return None
    # Seeds logged at other rollout sizes: each on one grid over the steps that all of them span.
    lo, hi = max(c[0][0] for c in curves), min(c[0][-1] for c in curves)
    n = max(len(c[0]) for c in curves)
    grid = np.linspace(lo, hi, n)
    return grid, np.stack([np.interp(grid, x, y) for x, y in curves])


def training_curves(runs: list[tables.Run], envs, path: Path, title: str) -> Path | None:
    """One column per env; a second row of panels for the VRBFN variants where a task has
    any (:func:`panels`); ``None`` if no run has a curve."""
    plt = _plt()
    split = {env: panels(tables.rows_of(runs, (env,))) for env in envs}
    n_rows = max(len(p) for p in split.values())
    fig, axes = plt.subplots(
        n_rows, len(envs), figsize=(4.6 * len(envs), 3.5 * n_rows), squeeze=False
    )
    drawn, taken = False, {}
    for col, env in enumerate(envs):
        for row in range(n_rows):
            ax = axes[row][col]
            if row >= len(split[env]):
                ax.axis("off")
                continue
            name, rows = split[env][row]
            for m in rows:
                got = _mean_curve(runs, env, m)
                if got is None:
                    continue
                x, ys = got
                look = style(m, taken)
                label = f"{tables.row_label(m)} ({len(ys)})"
                ax.plot(x, ys.mean(0), lw=2, label=label, **look)
                if len(ys) > 1:
                    ax.fill_between(x, ys.min(0), ys.max(0), color=look["color"], alpha=0.15)
                drawn = True
            ax.set_title(f"{env}: {name}", fontsize=10)
            ax.set_xlabel("env steps")
            ax.set_ylabel("training native return")
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    fig.suptitle(f"{title}: mean over seeds (their number in brackets), min to max shaded")
    fig.tight_layout()
    if drawn:
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path if drawn else None


def noise_curves(runs: list[tables.Run], path: Path) -> Path | None:
    """Per env with a noise study: test score against the noise level, one line per method."""
    studied = [(r, s) for r in runs if (s := tables.study_of(r, "noise"))]
    envs = sorted({r.env for r, _ in studied})
    if not envs:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(envs), 2, figsize=(8.6, 3.1 * len(envs)), squeeze=False)
    taken = {}
    for row, env in zip(axes, envs, strict=True):
        for ax, kind in zip(row, ("gaussian", "salt_pepper"), strict=True):
            for m in tables.rows_of([r for r, _ in studied], (env,)):
                recs = [s for r, s in studied if (r.env, r.row) == (env, m)]
                if not recs:
                    continue
                levels = [p["level"] for p in recs[0]["curves"][kind]]
                means = [
                    np.mean([s["curves"][kind][i]["eval"]["native_return"]["mean"] for s in recs])
                    for i in range(len(levels))
                ]
                stood = tables.STAND_IN * any("stand_in" in s for s in recs)
                label = f"{tables.row_label(m)} ({len(recs)}{stood})"
                ax.plot(levels, means, marker="o", label=label, **style(m, taken))
            ax.set_title(f"{env}: {kind.replace('_', '-')}")
            ax.set_xlabel("sigma" if kind == "gaussian" else "share of pixels")
            ax.set_ylabel("test native return")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    if any("stand_in" in s for _, s in studied):
        fig.suptitle(
            f"(n): seeds; {tables.STAND_IN}: a study of a run trained again in the cell's place",
            fontsize=8,
        )
    return _save(fig, path)


def performance_profile(
    runs: list[tables.Run], path: Path, policy: str, envs=tables.ENVS_T1, name: str = "Table 1"
) -> Path | None:
    """rliable's performance profile of a table's normalised scores (``tables.floors``: 0, the
    paper's VRBFN: 1): for each tau, the share of (seed, task) runs scoring above it, with its
    95 % bootstrap band. None while no method has 2 seeds on every task."""
    scores, _ = tables.normalised_scores(runs, policy, None, envs)  # runs at the budget already
    if not scores:
        return None
    plt = _plt()
    taus = np.linspace(-0.5, 2.0, 101)
    profiles, bands = stats.performance_profile(scores, taus)
    split = panels(tables.rows_of(runs, envs))
    split = [(panel, [m for m in rows if m in scores]) for panel, rows in split]
    fig, axes = plt.subplots(1, len(split), figsize=(6.2 * len(split), 4.0), squeeze=False)
    taken = {}
    for ax, (title, rows) in zip(axes[0], split, strict=True):
        for m in rows:
            n = scores[m].shape[0]
            look = style(m, taken)
            ax.plot(taus, profiles[m], lw=2, label=f"{tables.row_label(m)} ({n} seeds)", **look)
            ax.fill_between(taus, bands[m][0], bands[m][1], color=look["color"], alpha=0.15)
        ax.axvline(1.0, color="0.5", ls=":", lw=1)
        zero = "paper's random" if envs == tables.ENVS_T1 else "our random action"
        ax.set_xlabel(f"normalised score tau (0: {zero}, 1: paper's VRBFN)")
        ax.set_ylabel("share of runs with score > tau")
        ax.set_title(f"{title}: {name} tasks, {policy} test episodes", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def task_frame(cfg: dict) -> np.ndarray:
    """``uint8[H, W, C]``: the first frame of the first training env of the run of ``cfg`` (a
    saved config dict), to draw its fields over."""
    from vrbfn_jax import config as C
    from vrbfn_jax import dark

    plan = C.resolve(C.from_dict(cfg))
    seed = plan.cfg.seed
    return dark.random_frames(plan, [seed, 0, 0], 1, np.random.default_rng(seed))[0]


def draw_fields(ax, frame: np.ndarray, rbf, color: str = "C6", start=None) -> None:
    """``rbf`` (``extract.RBFParams``) over ``frame``: each field's centre and one-sigma ellipse
    in ``color``; with ``start``, instead an arrow from each centre's place in ``start`` to its
    place in ``rbf``."""
    from matplotlib.patches import Ellipse

    from vrbfn_jax import extract

    h, w = frame.shape[:2]
    ax.imshow(frame, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    centres, sizes = extract.field_geometry(rbf, h, w)
    if start is None:
        for (cx, cy), (sx, sy) in zip(centres, sizes, strict=True):
            ax.add_patch(Ellipse((cx, cy), 2 * sx, 2 * sy, fill=False, ec=color, lw=0.5, alpha=0.6))
        ax.scatter(centres[:, 0], centres[:, 1], s=2, color=color)
    else:
        a = extract.field_geometry(start, h, w)[0]
        d = centres - a
        ax.quiver(
            a[:, 0],
            a[:, 1],
            d[:, 0],
            d[:, 1],
            color=color,
            angles="xy",
            scale_units="xy",
            scale=1,
            width=0.004,
        )
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])


def moved(start, end, h: int, w: int) -> dict[str, np.ndarray]:
    """How far each field went, float32[N] each: ``centre`` (pixels), and ``width`` and
    ``colour_width``, log-ratios of the end's widths to the start's (mean over axes, channels)."""
    a, b = np.asarray(start.mu_xy), np.asarray(end.mu_xy)
    return {
        "centre": np.hypot((b - a)[:, 0] * w, (b - a)[:, 1] * h),
        "width": np.log(np.asarray(end.sigma_xy) / np.asarray(start.sigma_xy)).mean(axis=1),
        "colour_width": np.log(np.asarray(end.sigma_z) / np.asarray(start.sigma_z)).mean(axis=1),
    }


def fields_figure(run: tables.Run, path: Path) -> Path | None:
    """The fields of a ``vrbfn_learned`` run as drawn and after training, over a frame of its
    task, and how far they moved. None when its ``fields.npz`` has fewer than two snapshots."""
    from vrbfn_jax import rundir

    snaps = rundir.read_fields(run.path)
    if len(snaps) < 2:
        return None
    first, last = snaps[min(snaps)], snaps[max(snaps)]
    frame = task_frame(rundir.read_config(run.path))
    h, w = frame.shape[:2]
    color = COLORS["vrbfn_learned"]
    fig, axes = _plt().subplots(1, 4, figsize=(16, 4.3))
    draw_fields(axes[0], frame, first, "w")
    axes[0].set_title("as drawn (the vrbfn of this seed)", fontsize=9)
    draw_fields(axes[1], frame, last, color)
    axes[1].set_title(f"at update {max(snaps)}", fontsize=9)
    draw_fields(axes[2], frame, last, color, start=first)
    axes[2].set_title("where each centre went", fontsize=9)
    d = moved(first, last, h, w)
    axes[3].hist(d["centre"], bins=30, color=color)
    axes[3].set_xlabel("distance a centre moved (pixels)")
    axes[3].set_ylabel("fields")
    axes[3].set_title(
        f"centres moved {np.median(d['centre']):.1f} px (median)\n"
        f"widths x{np.exp(np.median(d['width'])):.2f}, "
        f"colour widths x{np.exp(np.median(d['colour_width'])):.2f} (medians)",
        fontsize=9,
    )
    axes[3].grid(alpha=0.3)
    fig.suptitle(f"{run.env}, seed {run.seed}: vrbfn_learned's receptive fields")
    return _save(fig, path)


def build(runs: list[tables.Run], out: Path, policy: str = "greedy") -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    suffix = "" if policy == "greedy" else f"_{policy}"
    made = [
        performance_profile(runs, out / f"profile_table1{suffix}.png", policy),
        performance_profile(
            runs, out / f"profile_table2{suffix}.png", policy, tables.ENVS_T2, "Table 2"
        ),
        training_curves(runs, tables.ENVS_T1, out / "figure9_vizdoom.png", "ViZDoom (Figure 9)"),
        training_curves(
            runs, tables.ENVS_T2, out / "figure10_pybullet.png", "PyBullet (Figure 10)"
        ),
        noise_curves(runs, out / "noise.png"),
    ]
    if policy == "greedy":  # the fields do not depend on the policy tested
        learned = [r for r in runs if r.method == "vrbfn_learned" and not r.label]
        for env in sorted({r.env for r in learned}):
            first = min((r for r in learned if r.env == env), key=lambda r: r.seed)
            made.append(fields_figure(first, out / f"fields_{env}.png"))
    return [p for p in made if p is not None]
