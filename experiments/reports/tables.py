"""Tables from run directories: the builders that ``experiments.aggregate`` renders.

Data flow: run directories ``<root>/<env>/<method>/seed<k>/`` -> :func:`find_runs` -> ``Run``s
-> :func:`pool` per (env, method) -> a table builder (:func:`table1`, :func:`table2`) ->
``Table`` -> markdown and JSON. A later study adds its own builder beside these, on the same
``Run``s and ``Table``.

How a cell is summarised (the paper: "mean +- std on 5 different initializations", 1000 test
episodes each):

- **pooled**: the mean and std over every test episode of every seed, as if one sample (the
  population std, as each eval.json's), computed exactly from each seed's count, mean and std;
- **spread**: the mean and std (ddof 1) of the per-seed means: how much the seed moves it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from experiments.reports import stats

ENVS_T1 = ("dtc", "hgs", "mwh")
ENVS_T2 = ("loc", "reach")
METHODS = ("cnn", "vrbfn", "cnn_auto", "cnn_rdm", "resnet", "auto", "random")  # the paper's order
LABELS = {
    "cnn": "CNN",
    "vrbfn": "VRBFN",
    "cnn_auto": "CNNauto",
    "cnn_rdm": "CNNrdm",
    "resnet": "RESNet",
    "auto": "Auto",
    "random": "Random action",
    "vrbfn_learned": "VRBFN, learned fields",
}
# Methods beyond the paper's: a row after the method named, only where they have a run.
AFTER = {"vrbfn_learned": "vrbfn"}

# The paper's Table 1 (native ViZDoom reward) and Table 2 (loc: the native return; reach: read
# as the outcome, +1 a success and -1 a failure: see results/README.md), mean and std.
PAPER = {
    "dtc": {
        "cnn": (10.5, 4.8),
        "vrbfn": (18.7, 3.7),
        "cnn_auto": (9.0, 3.2),
        "cnn_rdm": (10.0, 5.4),
        "resnet": (16.5, 3.7),
        "auto": (2.0, 2.4),
        "random": (0.14, 0.93),
    },
    "hgs": {
        "cnn": (351, 119),
        "vrbfn": (744, 435),
        "cnn_auto": (392, 166),
        "cnn_rdm": (510, 310),
        "resnet": (312, 65),
        "auto": (414, 199),
        "random": (308, 62),
    },
    "mwh": {
        "cnn": (-0.07, 0.37),
        "vrbfn": (0.75, 0.47),
        "cnn_auto": (0.19, 0.55),
        "cnn_rdm": (0.23, 0.57),
        "resnet": (0.23, 0.57),
        "auto": (-0.03, 0.43),
        "random": (-0.07, 0.38),
    },
    "loc": {
        "cnn": (0.27, 0.94),
        "vrbfn": (0.45, 0.86),
        "cnn_auto": (0.15, 0.95),
        "cnn_rdm": (0.73, 0.63),
        "resnet": (0.95, 0.27),
        "auto": (0.39, 0.87),
    },
    "reach": {
        "cnn": (-1.0, None),
        "vrbfn": (-0.60, 0.72),
        "cnn_auto": (-1.0, None),
        "cnn_rdm": (-0.60, 0.64),
        "resnet": (-0.83, 0.5),
        "auto": (-0.98, 0.15),
    },
}
# Which eval.json statistic a table's column reports.
STATISTIC = {"dtc": "native_return", "hgs": "native_return", "mwh": "native_return"}
STATISTIC |= {"loc": "native_return", "reach": "outcome"}


@dataclasses.dataclass(frozen=True)
class Run:
    """One trained and evaluated run directory."""

    env: str
    method: str
    seed: int
    path: Path
    steps: int
    evals: dict  # policy ("greedy", "sample") -> that eval.json
    label: str = ""  # a run variant (``--label``): its own row, "method (label)"
    machine: str = ""  # the machine type its config.json records (``vrbfn_jax.record``)
    backfilled: bool = False  # its record was filled in afterwards (``filled_in_afterwards``)

    @property
    def row(self) -> str:
        """The row the run belongs to: its method, or ``method-label``."""
        return f"{self.method}-{self.label}" if self.label else self.method


def find_runs(roots: Iterable[Path | str]) -> list[Run]:
    """Every ``<root>/<env>/<method>/seed<k>/`` with a config and a test evaluation. Other
    folders (``ablations/``, a pretraining cache) are not cells. A cell found under two roots
    is taken from the first."""
    out: dict[tuple, Run] = {}
    for root in map(Path, roots):
        for cfg_file in sorted(root.glob("*/*/seed*/config.json")):
            path = cfg_file.parent
            saved = json.loads(cfg_file.read_text())
            cfg = saved["config"]
            machine = (saved.get("record") or {}).get("machine") or saved.get("machine") or {}
            label = cfg.get("label", "")
            row = f"{cfg['method']}-{label}" if label else cfg["method"]
            where = (path.parent.parent.name, path.parent.name, path.name)
            if where != (cfg["env"], row, f"seed{cfg['seed']}"):
                continue
            evals = {}
            for policy, name in (("greedy", "eval.json"), ("sample", "eval_sample.json")):
                f = path / name
                if f.exists() and (ev := json.loads(f.read_text())).get("episodes"):
                    evals[policy] = ev
            key = (cfg["env"], row, cfg["seed"])
            records = [
                saved.get("record") or {},
                *(ev.get("record") or {} for ev in evals.values()),
            ]
            backfilled = any(rec.get("filled_in_afterwards") for rec in records)
            if evals and key not in out:
                out[key] = Run(
                    cfg["env"],
                    cfg["method"],
                    cfg["seed"],
                    path,
                    int(cfg["steps"]),
                    evals,
                    label,
                    machine_type(machine),
                    backfilled,
                )
    return sorted(out.values(), key=lambda r: (r.env, r.row, r.seed))


def pool(stats: list[dict]) -> dict:
    """Pooled and per-seed summaries of ``[{"n", "mean", "std"}, ...]`` (one per seed)."""
    n = sum(s["n"] for s in stats)
    mean = sum(s["n"] * s["mean"] for s in stats) / n
    var = sum(s["n"] * (s["std"] ** 2 + (s["mean"] - mean) ** 2) for s in stats) / n
    means = [s["mean"] for s in stats]
    spread = (
        math.sqrt(sum((m - sum(means) / len(means)) ** 2 for m in means) / (len(means) - 1))
        if len(means) > 1
        else None
    )
    return {
        "seeds": len(stats),
        "episodes": n,
        "mean": mean,
        "std": math.sqrt(var),
        "seed_means": means,
        "seed_mean_std": spread,
    }


def _pick(run: Run, policy: str) -> dict | None:
    # random's one evaluation (eval.json, uniform actions) stands for every policy.
    return run.evals.get("greedy" if run.method == "random" else policy)


def cell(runs: list[Run], statistic: str, policy: str) -> dict | None:
    """One (env, method) cell from its runs, or None if none has ``policy``'s evaluation."""
    chosen = [(r, _pick(r, policy)) for r in runs if _pick(r, policy) is not None]
    if not chosen:
        return None
    out = pool([{"n": ev["episodes"], **ev[statistic]} for _, ev in chosen])
    out["runs"] = [str(r.path) for r, _ in chosen]
    out["seed_ids"] = [r.seed for r, _ in chosen]
    out["seed_ci"] = stats.seed_interval(out["seed_means"])
    out["machines"] = sorted({r.machine for r, _ in chosen})
    out["backfilled"] = sum(r.backfilled for r, _ in chosen)
    if all("success_rate" in ev for _, ev in chosen):
        n = sum(ev["episodes"] for _, ev in chosen)
        out["success_rate"] = sum(ev["success_rate"] * ev["episodes"] for _, ev in chosen) / n
    return out


@dataclasses.dataclass(frozen=True)
class Table:
    """A comparison grid: ``cells[row][column]`` (raw, None: no run), its rendering ``text``,
    and the paper's ``paper[row][column]`` ((mean, std) or (mean, None), None: not given)."""

    name: str
    title: str
    rows: tuple[str, ...]
    row_labels: tuple[str, ...]
    columns: tuple[str, ...]
    cells: dict
    text: dict
    paper: dict
    notes: tuple[str, ...] = ()
    with_paper: bool = True  # each column beside the paper's; False: ours only

    def markdown(self) -> str:
        if self.with_paper:
            head = "| | " + " | ".join(f"{c}: ours | {c}: paper" for c in self.columns) + " |"
        else:
            head = "| | " + " | ".join(self.columns) + " |"
        width = 1 + (2 if self.with_paper else 1) * len(self.columns)
        lines = [f"## {self.title}", "", head, "|---" * width + "|"]
        for r, label in zip(self.rows, self.row_labels, strict=True):
            row = [label]
            for c in self.columns:
                row.append(self.text[r][c])
                if self.with_paper:
                    row.append(_fmt_paper(self.paper.get(r, {}).get(c)))
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", *self.notes]
        return "\n".join(lines) + "\n"

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _num(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 100 else f"{x:.0f}"


def _seeds(c: dict) -> str:
    spread = "" if c["seed_mean_std"] is None else f"; seed means sd {_num(c['seed_mean_std'])}"
    return f"({c['seeds']} seed{'s' if c['seeds'] > 1 else ''}{spread})"


def machine_type(m: dict) -> str:
    from vrbfn_jax import record

    return record.machine_type(m) if m.get("cpu") else "not recorded"


def machine_id(kind: str) -> str:
    """A machine type's short name in a cell: its hash; ``<model>?`` for a run that recorded
    its CPU model but not its flags; ``?`` for one that recorded neither."""
    if kind.endswith("[flags unknown]"):
        words = [w for w in kind.replace("(R)", "").split() if w[0].isupper() and w != "Intel"]
        return (words[0] if words else "cpu") + "?"
    return kind[kind.rindex("[") + 1 : -1] if kind.endswith("]") and "[" in kind else "?"


def _fmt_cell(c: dict | None) -> str:
    if c is None:
        return "no run"
    text = f"{_num(c['mean'])} +- {_num(c['std'])}"
    if "success_rate" in c:
        text += f", {c['success_rate']:.0%} successes"
    text = f"{text} {_seeds(c)}"
    if c.get("seed_ci"):
        ci = c["seed_ci"]
        text += f"; seeds' mean {_num(ci['mean'])} [{_num(ci['low'])}, {_num(ci['high'])}]"
    if c.get("machines"):
        text += " on " + ", ".join(machine_id(k) for k in c["machines"])
    return text + (f" {BACKFILLED}" if c.get("backfilled") else "")


BACKFILLED = "†"


def backfill_note(cells: dict) -> str | None:
    """The note under a table whose cells hold runs with a record filled in afterwards."""
    marked = [c for row in cells.values() for c in row.values() if c and c.get("backfilled")]
    if not marked:
        return None
    n = sum(c["backfilled"] for c in marked)
    return (
        f"{BACKFILLED}: {n} of the runs in the cells so marked carry a record filled in "
        "afterwards (`filled_in_afterwards`: command, commit, date and machine recovered from "
        "what the run held, no wall time or dirty flag; `results/README.md`)."
    )


def _fmt_paper(p: tuple | None) -> str:
    if p is None:
        return "-"
    return _num(p[0]) if p[1] is None else f"{_num(p[0])} +- {_num(p[1])}"


def _budget(runs: list[Run], steps: int | None) -> list[Run]:
    return [r for r in runs if steps is None or r.steps == steps]


def rows_of(runs: list[Run], envs, methods: tuple[str, ...] = METHODS) -> tuple[str, ...]:
    """``methods`` (the paper's), then after each its own method of ours (``AFTER``) and its
    labelled variants where ``runs`` hold one on one of ``envs``."""
    variants = sorted({r.row for r in runs if r.label and r.env in envs})
    run_methods = {r.method for r in runs if r.env in envs}
    out = []
    for m in methods:
        extra = [e for e, after in AFTER.items() if after == m and e in run_methods]
        for k in (m, *extra):
            out += [k, *(v for v in variants if v.split("-", 1)[0] == k)]
    return tuple(out)


def row_label(row: str) -> str:
    method, _, label = row.partition("-")
    return f"{LABELS[method]} ({label})" if label else LABELS[method]


def _grid(runs: list[Run], envs, policy: str, steps: int | None) -> dict:
    cells = {}
    for m in rows_of(runs, envs):
        cells[m] = {}
        for e in envs:
            here = _budget([r for r in runs if (r.env, r.row) == (e, m)], steps)
            cells[m][e] = cell(here, STATISTIC[e], policy)
    return cells


def _text(cells: dict, fmt=_fmt_cell) -> dict:
    return {r: {c: fmt(v) for c, v in row.items()} for r, row in cells.items()}


def _by_method(paper_by_env: dict, envs, methods) -> dict:
    return {m: {e: paper_by_env.get(e, {}).get(m) for e in envs} for m in methods}


def _notes(policy: str, steps: int | None, cells: dict | None = None) -> tuple[str, ...]:
    budget = "any budget" if steps is None else f"{steps:,} training steps"
    notes = [
        f"Ours: {policy} test episodes, runs at {budget}; mean +- std over the pooled episodes of "
        "every seed (the paper's reading), with the number of seeds and the std of the per-seed "
        "means; then the mean of the per-seed means with its 95 % stratified bootstrap interval "
        f"over seeds (rliable, {stats.REPS:,} resamples, bootstrap seed {stats.BOOTSTRAP_SEED}), "
        "and the machine types the seeds ran on. Random action: uniform random actions, one "
        "evaluation per seed."
    ]
    kinds = sorted(
        {k for row in (cells or {}).values() for c in row.values() if c for k in c["machines"]}
    )
    if kinds:
        legend = "; ".join(
            f"{machine_id(k)}: {k.removesuffix(' [flags unknown]')}"
            + (", its flags not recorded" if k.endswith("[flags unknown]") else "")
            for k in kinds
            if machine_id(k) != "?"
        )
        if any(machine_id(k) == "?" for k in kinds):
            legend += ("; " if legend else "") + "?: a run that recorded no machine"
        notes.append(f"Machine types (CPU model and the flags XLA compiles for): {legend}.")
    if note := backfill_note(cells or {}):
        notes.append(note)
    return tuple(notes)


def _results_table(name, title, envs, runs, policy, steps) -> Table:
    cells = _grid(runs, envs, policy, steps)
    rows = tuple(cells)
    return Table(
        name,
        title,
        rows,
        tuple(row_label(r) for r in rows),
        envs,
        cells,
        _text(cells),
        _by_method(PAPER, envs, rows),
        _notes(policy, steps, cells),
    )


def table1(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 1: ViZDoom, native reward."""
    title = "Table 1: ViZDoom tasks, native reward (1000 test episodes per seed)"
    return _results_table("table1", title, ENVS_T1, runs, policy, steps)


def table2(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 2: PyBullet tasks; loc's native return, reach's outcome (+1/-1)."""
    title = "Table 2: PyBullet tasks: loc native return, reach outcome (+1 success, -1 failure)"
    t = _results_table("table2", title, ENVS_T2, runs, policy, steps)
    return dataclasses.replace(t, notes=(*t.notes, reach_reading()))


def reach_reading() -> str:
    """Which spread the paper's reach column gives: over pooled episodes, a +-1 outcome of mean
    m has a std of sqrt(1 - m^2), which its cells do not match."""
    said, below = [], True
    for m, (mean, std) in ((m, PAPER["reach"][m]) for m in METHODS if m in PAPER["reach"]):
        if std is None:
            continue
        pooled = math.sqrt(1 - mean**2)
        below &= std < pooled
        said.append(f"{LABELS[m]} {_num(mean)} +- {_num(std)} (episodes: {_num(pooled)})")
    verdict = (
        "each of its +- is below its pooled-episode std, as a spread over seeds' means would be"
        if below
        else "its +- is not always below the pooled-episode std"
    )
    return (
        "reach, read as the paper reads it: over pooled episodes a +-1 outcome of mean m has a std "
        "of sqrt(1 - m^2); the paper's cells against it: "
        + "; ".join(said)
        + f". So {verdict} (each cell here gives both: the pooled episodes' std and the std of "
        "the seeds' means)."
    )


# -- across the three ViZDoom tasks, on normalised scores (rliable) ---------------------------


def _every(envs) -> str:
    return {2: "both", 3: "all three"}.get(len(envs), f"all {len(envs)}")


def floors(runs: list[Run], envs, policy: str, steps: int | None) -> dict[str, float] | None:
    """The 0 of each task's normalised score: the paper's random agent on the ViZDoom tasks;
    on the PyBullet tasks, where the paper has none, our random-action cell's seeds' mean
    (None while a task has no such cell)."""
    if all(PAPER.get(e, {}).get("random") for e in envs):
        return {e: PAPER[e]["random"][0] for e in envs}
    out = {}
    for e in envs:
        c = cell(
            _budget([r for r in runs if (r.env, r.row) == (e, "random")], steps),
            STATISTIC[e],
            policy,
        )
        if c is None:
            return None
        out[e] = (c.get("seed_ci") or {"mean": c["mean"]})["mean"]
    return out


def normalised_scores(
    runs: list[Run], policy: str, steps: int | None, envs=ENVS_T1
) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Per row, the normalised per-seed scores ``[seeds, tasks]`` of ``envs``, on the seeds that
    it has on all of them (at least 2): 0 is each task's :func:`floors`, 1 the paper's VRBFN.
    For the other rows, why they are left out."""
    scores, missing = {}, {}
    zero = floors(runs, envs, policy, steps)
    if zero is None:
        return {}, {"random": "a task has no random-action cell to normalise by"}
    for row in rows_of(runs, envs):
        by_env = {}
        for e in envs:
            here = _budget([r for r in runs if (r.env, r.row) == (e, row)], steps)
            by_env[e] = {r.seed: ev[STATISTIC[e]]["mean"] for r in here if (ev := _pick(r, policy))}
        common = sorted(set.intersection(*(set(v) for v in by_env.values())))
        if len(common) < 2:
            have = ", ".join(f"{e} {len(v)}" for e, v in by_env.items())
            missing[row] = f"seeds per task: {have}; needs 2 or more on {_every(envs)}"
            continue
        ref = lambda e: PAPER[e]["vrbfn"][0]  # noqa: E731
        scores[row] = np.array(
            [[stats.normalise(by_env[e][s], zero[e], ref(e)) for e in envs] for s in common]
        )
    return scores, missing


def _fmt_ci(x: dict) -> str:
    return f"{x['value']:.2f} [{x['low']:.2f}, {x['high']:.2f}]"


def table1_across(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """Table 1 across its three tasks, as rliable reads few seeds: IQM and mean of normalised
    scores with stratified bootstrap intervals, and the probability that VRBFN improves on
    each method."""
    zero = (
        "(score - paper's random) / (paper's VRBFN - paper's random), so 0 is the paper's "
        "random agent and 1 the paper's VRBFN"
    )
    return _across("table1_across", "Table 1", ENVS_T1, zero, runs, policy, steps)


def table2_across(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """Table 2 across loc and reach, as :func:`table1_across`, normalised between our
    random-action cell (the paper reports none) and the paper's VRBFN."""
    zero = (
        "(score - our random action's) / (paper's VRBFN - our random action's), so 0 is our "
        "random-action cell's seeds' mean (the paper has none) and 1 the paper's VRBFN"
    )
    return _across("table2_across", "Table 2", ENVS_T2, zero, runs, policy, steps)


def _across(name, table, envs, zero, runs, policy, steps) -> Table:
    scores, missing = normalised_scores(runs, policy, steps, envs)
    est = stats.across_tasks(scores, "vrbfn") if "vrbfn" in scores else {}
    columns = ("IQM", "mean", "P(VRBFN > it)", "seeds")
    rows = tuple(r for r in rows_of(runs, envs) if r in est)
    at = _budget(runs, steps)
    back = {r: sum(x.backfilled for x in at if x.row == r and x.env in envs) for r in rows}
    for r in rows:
        est[r]["backfilled"] = back[r]
    text = {
        r: {
            "IQM": _fmt_ci(est[r]["iqm"]),
            "mean": _fmt_ci(est[r]["mean"]),
            "P(VRBFN > it)": _fmt_ci(est[r]["p_reference_better"])
            if "p_reference_better" in est[r]
            else "-",
            "seeds": _mark(f"{est[r]['seeds']} on each task", back[r]),
        }
        for r in rows
    }
    notes = [
        f"Normalised score per seed and task: {zero}; "
        f"{policy} test episodes. IQM: the interquartile mean over every (seed, task); "
        "P(VRBFN > it): the probability that a VRBFN run beats a run of that method on a task "
        "(Mann-Whitney), averaged over tasks. 95 % stratified bootstrap intervals (rliable, "
        f"{stats.REPS:,} resamples, each method's bootstrap seeded from {stats.BOOTSTRAP_SEED} and "
        f"its name); each method on the seeds it has on {_every(envs)} tasks."
    ]
    if any(back.values()):
        notes.append(
            f"{BACKFILLED}: a row that pools runs whose record was filled in afterwards "
            "(`filled_in_afterwards`: no wall time or dirty flag; `results/README.md`)."
        )
    if missing:
        notes.append(
            f"Not yet on {_every(envs)} tasks: "
            + "; ".join(f"{row_label(r)} ({why})" for r, why in missing.items())
            + "."
        )
    return Table(
        name,
        f"{table} across its tasks: normalised scores, intervals for few seeds",
        rows,
        tuple(row_label(r) for r in rows),
        columns,
        est,
        text,
        {},
        tuple(notes),
        with_paper=False,
    )


# -- the studies (section 7), read from each run's study_<name>.json -------------------------

PAPER_T3 = {  # 320 x 240 rescaled to 64 x 64
    "vrbfn": {"dtc": (14.69, 6.79), "hgs": (698, 417), "mwh": (0.78, 0.43)},
    "resnet": {"dtc": (6.19, 5.83), "hgs": (338, 101), "mwh": (0.09, 0.51)},
    "cnn": {"dtc": (1.01, 1.75), "hgs": (348, 103), "mwh": (-0.10, 0.31)},
    "cnn_auto": {"dtc": (0.33, 1.03), "hgs": (342, 101), "mwh": (0.06, 0.49)},
    "cnn_rdm": {"dtc": (5.03, 3.19), "hgs": (501, 279), "mwh": (0.1, 0.51)},
    "auto": {"dtc": (-0.07, 0.91), "hgs": (311, 80), "mwh": (-0.21, None)},
}
PAPER_FEATURE_MSE_DTC = {"auto": 7.53, "resnet": 0.52, "cnn_rdm": 0.04, "vrbfn": 0.003}
PAPER_T4 = {  # (size, method); the paper's 128 x 128 dtc cells are unreadable in its text
    "128 vrbfn": {"hgs": (777, 444), "mwh": (0.69, 0.50)},
    "128 resnet": {"hgs": (300, 50), "mwh": (-0.16, 0.21)},
    "256 vrbfn": {"dtc": (16.62, 3.18), "hgs": (710, 431), "mwh": (0.51, 0.57)},
    "256 resnet": {"dtc": (-0.71, 0.65), "hgs": (306, 57), "mwh": (-0.18, 0.17)},
}
TAU_COLUMNS = ("none", "0.01", "0.1", "0.2")
PAPER_T5 = {  # vrbfn: % inactive (mean, std over 5 seeds) and the reward without them
    "dtc %": {"none": (0, None), "0.01": (36, 1), "0.1": (51, 1), "0.2": (60, 1)},
    "dtc reward": {
        "none": (18.7, 4.8),
        "0.01": (17.9, 3.9),
        "0.1": (18.97, 3.18),
        "0.2": (16.91, 4.58),
    },
    "hgs %": {"none": (0, None), "0.01": (42, 0.5), "0.1": (52, 1), "0.2": (57, 1)},
    "hgs reward": {"none": (744, 435), "0.01": (773, 465), "0.1": (706, 429), "0.2": (712, 441)},
    "mwh %": {"none": (0, None), "0.01": (13, 1), "0.1": (21, 2), "0.2": (26, 3)},
    "mwh reward": {
        "none": (0.75, 0.47),
        "0.01": (0.73, 0.48),
        "0.1": (0.72, 0.48),
        "0.2": (0.72, 0.49),
    },
    "loc %": {"none": (0, None), "0.01": (12, 1), "0.1": (26, 1), "0.2": (32, 1)},
    "loc reward": {
        "none": (0.45, 0.86),
        "0.01": (0.23, 0.93),
        "0.1": (0.32, 0.90),
        "0.2": (0.15, 0.96),
    },
    "reach %": {"none": (0, None), "0.01": (18, 1), "0.1": (32, 1.5), "0.2": (39, 1)},
    "reach reward": {
        "none": (-0.6, 0.72),
        "0.01": (-0.43, 0.64),
        "0.1": (-0.52, 0.6),
        "0.2": (-0.68, 0.5),
    },
}
STUDY_METHODS = ("vrbfn", "resnet", "cnn", "cnn_auto", "cnn_rdm", "auto")


# A run trained again in a cell's place (``rundir.RETRAINED``) is another run: no table of
# scores reads it (``find_runs`` globs one level up), but a study of it stands in for the cell's
# own, marked, where the study carries its own clean score beside the perturbed one (resize:
# 160 x 120; noise: level 0), so that no figure mixes the two runs.
STANDS_IN = ("resize", "noise")
STAND_IN = "‡"


def study_of(run: Run, name: str) -> dict | None:
    """The cell's ``study_<name>.json``, else (``STANDS_IN``) that of the run trained again in
    its place, with ``stand_in``: that run's folder under the cell's root."""
    f = run.path / f"study_{name}.json"
    if f.exists():
        return json.loads(f.read_text())
    if name not in STANDS_IN:
        return None
    from vrbfn_jax.rundir import RETRAINED

    root = run.path.parents[2]
    pattern = f"{RETRAINED}/*/{run.env}/{run.path.parent.name}/{run.path.name}/{f.name}"
    for other in sorted(root.glob(pattern)):
        stand_in = other.parent.relative_to(root).as_posix()
        return {**json.loads(other.read_text()), "stand_in": stand_in}
    return None


def rests_on_backfill(run: Run, study: dict | None = None) -> bool:
    """Whether a figure from ``run`` (and its ``study``) rests on a record filled in afterwards
    (a stand-in's study rests on its own run, not on the cell's)."""
    study = study or {}
    own = run.backfilled and "stand_in" not in study
    return own or bool(study.get("record", {}).get("filled_in_afterwards"))


def _mark(text: str, n: int, stood_in: int = 0) -> str:
    marks = BACKFILLED * bool(n) + STAND_IN * bool(stood_in)
    return f"{text} {marks}" if marks else text


def _study_note(marked: int, stood_in: int = 0) -> tuple[str, ...]:
    notes = []
    if marked:
        notes.append(
            f"{BACKFILLED}: a cell resting on {marked} run or study record(s) filled in "
            "afterwards (`filled_in_afterwards`: no wall time or dirty flag; `results/README.md`)."
        )
    if stood_in:
        notes.append(
            f"{STAND_IN}: {stood_in} stud{'y' if stood_in == 1 else 'ies'} in the cells so marked "
            "of a run trained again in the cell's place, on another machine type, where the "
            "cell's agent was not kept (`retrained/<type>/<env>/<method>/seed<k>/`, "
            "`experiments.tools.retrain`): another run than the cell's, so its own clean score "
            "stands beside its perturbed one."
        )
    return tuple(notes)


def _pool_evals(evals: list[dict], statistic: str) -> dict | None:
    if not evals:
        return None
    return pool([{"n": ev["episodes"], **ev[statistic]} for ev in evals])


def table3(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 3: frames rendered at 320 x 240, and the distances on paired states."""
    studied = [r for r in _budget(runs, steps) if study_of(r, "resize")]
    rows = rows_of(studied, ENVS_T1, STUDY_METHODS)
    cells, text, marked, stood_in = {}, {}, 0, 0
    for m in rows:
        cells[m], text[m] = {}, {}
        for e in ENVS_T1:
            pairs = [
                (r, s) for r in studied if (r.env, r.row) == (e, m) and (s := study_of(r, "resize"))
            ]
            recs = [s for _, s in pairs]
            back = sum(rests_on_backfill(r, s) for r, s in pairs)
            stood = sum("stand_in" in s for s in recs)
            marked += back
            stood_in += stood
            c = _pool_evals([s["evals"]["320x240"] for s in recs], "native_return")
            if c is not None:
                c["image_mse"] = sum(s["image_mse"] for s in recs) / len(recs)
                c["feature_mse"] = sum(s["feature_mse"] for s in recs) / len(recs)
                at = _pool_evals([s["evals"]["160x120"] for s in recs], "native_return")
                c["trained_resolution_mean"] = at["mean"]
                c["backfilled"] = back
                c["stand_ins"] = [s["stand_in"] for s in recs if "stand_in" in s]
            cells[m][e] = c
            text[m][e] = (
                "no study"
                if c is None
                else _mark(
                    f"{_num(c['mean'])} +- {_num(c['std'])} {_seeds(c)}; at 160x120 "
                    f"{_num(c['trained_resolution_mean'])}; MSE image {c['image_mse']:.3g}, "
                    f"features {c['feature_mse']:.3g}",
                    back,
                    stood,
                )
            )
    paper = {m: dict(PAPER_T3.get(m, {})) for m in rows}
    notes = (
        "Ours: `study_resize`, the run's eval policy; MSEs are means over seeds, on the same game "
        "states rendered both ways. Paper, dtc: image MSE 0.01; feature MSE "
        + ", ".join(f"{LABELS[m]} {v}" for m, v in PAPER_FEATURE_MSE_DTC.items())
        + ".",
        *_study_note(marked, stood_in),
    )
    return Table(
        "table3",
        "Table 3: ViZDoom frames rendered at 320 x 240, rescaled to 64 x 64",
        rows,
        tuple(row_label(m) for m in rows),
        ENVS_T1,
        cells,
        text,
        paper,
        notes,
    )


def _robustness(c: dict) -> str:
    n = len(c["values"])
    if not n and not c["n_a"]:
        return "no study"
    if ci := c["ci"]:
        head = f"**{_num(ci['mean'])}** [{_num(ci['low'])}, {_num(ci['high'])}]"
    else:
        head = _num(c["values"][0]) if n else "n/a"
    skipped = f"; {c['n_a']} n/a" if c["n_a"] else ""
    return _mark(
        f"{head} ({n} {'study' if n == 1 else 'studies'}{skipped})", c["backfilled"], c["stood_in"]
    )


PAPER_IMAGE_MSE_DTC = 0.01


def margin_kept(clean: float, moved: float, zero: float) -> float | None:
    """The share of its clean margin over ``zero`` (random actions) that a score keeps when
    perturbed: ``(moved - zero) / (clean - zero)``; None where the clean margin is 0 or less."""
    return (moved - zero) / (clean - zero) if clean - zero > 0 else None


def paper_robustness(method: str) -> tuple[tuple[float, None] | None, tuple[float, None] | None]:
    """The paper's own figures for ``table3_robustness``: the share of its clean margin over its
    random agent that ``method`` keeps at 320 x 240 (its Table 3 against its Table 1), averaged
    over the ViZDoom tasks where that margin is above 0, and its feature MSE over its image MSE
    (dtc only, the task it measured them on). None where the paper gives neither."""
    shares = [
        share
        for e, at in PAPER_T3.get(method, {}).items()
        if (share := margin_kept(PAPER[e][method][0], at[0], PAPER[e]["random"][0])) is not None
    ]
    kept = (sum(shares) / len(shares), None) if shares else None
    mse = PAPER_FEATURE_MSE_DTC.get(method)
    return kept, None if mse is None else (mse / PAPER_IMAGE_MSE_DTC, None)


def table3_robustness(
    runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000
) -> Table:
    """Table 3 summed up per method, over tasks and seeds: the share of its margin over random
    actions that a method keeps at 320 x 240, and its feature MSE as a ratio to the image MSE."""
    studied = [r for r in _budget(runs, steps) if study_of(r, "resize")]
    rows = rows_of(studied, ENVS_T1, STUDY_METHODS)
    zero = floors(runs, ENVS_T1, policy, steps)
    cols = ("margin kept at 320x240", "feature MSE / image MSE")
    cells, text = {}, {}
    for m in rows:
        kept = {"values": [], "n_a": 0, "backfilled": 0, "stood_in": 0}
        ratio = {"values": [], "n_a": 0, "backfilled": 0, "stood_in": 0}
        for r in studied:
            if r.row != m or r.env not in ENVS_T1:
                continue
            s = study_of(r, "resize")
            back = int(rests_on_backfill(r, s))
            share = margin_kept(
                s["evals"]["160x120"]["native_return"]["mean"],
                s["evals"]["320x240"]["native_return"]["mean"],
                zero[r.env],
            )
            if share is None:
                kept["n_a"] += 1
            else:
                kept["values"].append(share)
            ratio["values"].append(s["feature_mse"] / s["image_mse"])
            for c in (kept, ratio):
                c["backfilled"] += back
                c["stood_in"] += "stand_in" in s
        for c in (kept, ratio):
            c["ci"] = stats.seed_interval(c["values"])  # over studies: tasks and seeds pooled
        cells[m] = dict(zip(cols, (kept, ratio), strict=True))
        text[m] = {
            cols[0]: _robustness(kept),
            cols[1]: _robustness(ratio),
        }
    notes = (
        "Each resize study of Table 3 (a task and a seed) gives (score at 320 x 240 - random) / "
        "(score at 160 x 120 - random), random being the paper's random agent on that task "
        "(n/a where the clean margin is 0 or less), and the feature MSE over the image MSE on "
        "the same paired states. The mean over a method's studies, all tasks and seeds pooled, "
        "with its 95 % bootstrap interval (rliable); 1 keeps the whole margin. Paper: the same "
        "share from its Tables 1 and 3, the mean over its three tasks (leaving out a task where "
        "its clean margin is 0 or less), and its feature MSE over its image MSE "
        f"({PAPER_IMAGE_MSE_DTC}) on dtc, the one task it gives them for.",
        *_study_note(
            sum(c[cols[0]]["backfilled"] for c in cells.values()),
            sum(c[cols[0]]["stood_in"] for c in cells.values()),
        ),
    )
    return Table(
        "table3_robustness",
        "Table 3 per method: what survives frames rendered at 320 x 240",
        rows,
        tuple(row_label(m) for m in rows),
        cols,
        cells,
        text,
        {m: dict(zip(cols, paper_robustness(m), strict=True)) for m in rows},
        notes,
    )


NOISES = ("gaussian", "salt_pepper")


def half_margin_level(
    curve: list[dict], zero: float, statistic: str = "native_return"
) -> float | None | str:
    """The first noise level of a ``study_noise`` curve at which the score (``statistic``)
    keeps less than half its clean margin over random actions (``zero``): a level, None if it
    never falls so far, "n/a" if the clean score is not above random."""
    clean = curve[0]["eval"][statistic]["mean"]
    if margin_kept(clean, clean, zero) is None:
        return "n/a"
    for point in curve[1:]:
        if margin_kept(clean, point["eval"][statistic]["mean"], zero) < 0.5:
            return point["level"]
    return None


def noise_summary(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """Per method and task, from its noise studies: the first Gaussian sigma and the first
    salt-and-pepper share at which it keeps less than half its clean margin over random."""
    studied = [r for r in _budget(runs, steps) if study_of(r, "noise")]
    envs = tuple(e for e in (*ENVS_T1, *ENVS_T2) if any(r.env == e for r in studied))
    rows = rows_of(studied, envs, STUDY_METHODS)
    cells, text, stood_in = {}, {}, 0
    for m in rows:
        cells[m], text[m] = {}, {}
        for e in envs:
            zero = floors(runs, (e,), policy, steps)
            here = [(r.seed, study_of(r, "noise")) for r in studied if (r.env, r.row) == (e, m)]
            if not here or zero is None:
                cells[m][e], text[m][e] = None, "no study" if not here else "no random cell"
                continue
            levels = {
                k: [half_margin_level(s["curves"][k], zero[e], STATISTIC[e]) for _, s in here]
                for k in NOISES
            }
            stood = [s["stand_in"] for _, s in here if "stand_in" in s]
            cells[m][e] = {"seeds": [seed for seed, _ in here], **levels, "stand_ins": stood}
            stood_in += len(stood)
            shown = lambda v: "holds" if v is None else str(v)  # noqa: E731
            text[m][e] = _mark(
                f"sigma {', '.join(shown(v) for v in levels['gaussian'])}; "
                f"s&p {', '.join(shown(v) for v in levels['salt_pepper'])} "
                f"(seed{'s' * (len(here) > 1)} {', '.join(str(seed) for seed, _ in here)})",
                0,
                len(stood),
            )
    notes = (
        "Each noise study (100 test episodes a level, the run's eval policy): the first level "
        "at which the score (reach: the +-1 outcome) keeps less than half its clean margin "
        "over random actions (the paper's random agent on the ViZDoom tasks, our random-action "
        "cell on loc and reach); "
        "holds: never, up to sigma 0.2 or a share of 0.2; n/a: the clean score is not above "
        "random.",
        *_study_note(0, stood_in),
    )
    return Table(
        "noise_summary",
        "Pixel noise: where each method loses half its margin over random actions",
        rows,
        tuple(row_label(m) for m in rows),
        envs,
        cells,
        text,
        {},
        notes,
        with_paper=False,
    )


def table4(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 4: vrbfn and resnet on larger frames."""
    rows = tuple(f"{size} {m}" for size in (128, 256) for m in ("vrbfn", "resnet"))
    cells, text, marked = {}, {}, 0
    for row in rows:
        size, m = row.split()
        cells[row], text[row] = {}, {}
        for e in ENVS_T1:
            pairs = [
                (r, s, p)
                for r in _budget(runs, steps)
                if (r.env, r.row) == (e, m) and (s := study_of(r, "sizes"))
                for p in s["sizes"]
                if p["size"] == int(size)
            ]
            cells[row][e] = _pool_evals([p["eval"] for *_, p in pairs], "native_return")
            if cells[row][e] is not None:
                cells[row][e]["backfilled"] = sum(rests_on_backfill(r, s) for r, s, _ in pairs)
                marked += cells[row][e]["backfilled"]
            text[row][e] = "no study" if not pairs else _fmt_cell(cells[row][e])
    return Table(
        "table4",
        "Table 4: larger frames without retraining (vrbfn: masks recomputed; resnet: pooling)",
        rows,
        tuple(f"{r.split()[0]} x {r.split()[0]}, {LABELS[r.split()[1]]}" for r in rows),
        ENVS_T1,
        cells,
        text,
        PAPER_T4,
        ("Ours: `study_sizes`, the run's eval policy, pooled over seeds.", *_study_note(marked)),
    )


def table5(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 5: vrbfn's inactive inputs per tau, and the reward without them."""
    rows, cells, text, marked = [], {}, {}, 0
    for e in (*ENVS_T1, *ENVS_T2):
        recs = [
            (r, s)
            for r in _budget(runs, steps)
            if (r.env, r.row) == (e, "vrbfn") and (s := study_of(r, "sparsity"))
        ]
        back = sum(rests_on_backfill(r, s) for r, s in recs)
        share, reward = f"{e} %", f"{e} reward"
        rows += [share, reward]
        cells[share], cells[reward], text[share], text[reward] = {}, {}, {}, {}
        for col in TAU_COLUMNS:
            if not recs:
                cells[share][col] = cells[reward][col] = None
                text[share][col] = text[reward][col] = "no study"
                continue
            if col == "none":
                cells[share][col] = {"mean": 0.0}
                text[share][col] = "0%"
                c = _pool_evals([r.evals["greedy"] for r, _ in recs], STATISTIC[e])
            else:
                tau = float(col)
                # The paper's share: over 5 extractor seeds (those of the first run studied).
                sh, taus = recs[0][1]["inactive_share"], recs[0][1]["taus"]
                if tau not in taus:
                    cells[share][col] = cells[reward][col] = None
                    text[share][col] = text[reward][col] = "tau not studied"
                    continue
                i = taus.index(tau)
                mean = sh.get("mean", sh["run"])[i]
                std = sh["std"][i] if "std" in sh else None
                cells[share][col] = {"mean": 100 * mean, "std": None if std is None else 100 * std}
                text[share][col] = f"{100 * mean:.0f}%" + (
                    "" if std is None else f" +- {100 * std:.1f}%"
                )
                c = _pool_evals([s["pruned"][i]["eval"] for _, s in recs], STATISTIC[e])
            if c is not None:
                c["backfilled"] = back
                marked += back
            cells[reward][col] = c
            text[reward][col] = _fmt_cell(c)
    return Table(
        "table5",
        "Table 5: vrbfn's inactive inputs (largest value over 1000 frames below tau) and the "
        "reward without them",
        tuple(rows),
        tuple(rows),
        TAU_COLUMNS,
        cells,
        text,
        PAPER_T5,
        (
            "Ours: `study_sparsity`; the inactive share is the mean +- std over extractor seeds 0 "
            "to 4 on the first seed's frames, the reward without them pooled over the seeds "
            "studied "
            "(reach: the outcome, +1/-1).",
            *_study_note(marked),
        ),
    )


BUILDERS = {
    "table1": table1,
    "table1_across": table1_across,
    "table2": table2,
    "table2_across": table2_across,
    "table3": table3,
    "table3_robustness": table3_robustness,
    "noise_summary": noise_summary,
    "table4": table4,
    "table5": table5,
}
