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
}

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


def find_runs(roots: Iterable[Path | str]) -> list[Run]:
    """Every ``<root>/<env>/<method>/seed<k>/`` with a config and a test evaluation. Other
    folders (``ablations/``, a pretraining cache) are not cells. A cell found under two roots
    is taken from the first."""
    out: dict[tuple, Run] = {}
    for root in map(Path, roots):
        for cfg_file in sorted(root.glob("*/*/seed*/config.json")):
            path = cfg_file.parent
            cfg = json.loads(cfg_file.read_text())["config"]
            where = (path.parent.parent.name, path.parent.name, path.name)
            if where != (cfg["env"], cfg["method"], f"seed{cfg['seed']}"):
                continue
            evals = {}
            for policy, name in (("greedy", "eval.json"), ("sample", "eval_sample.json")):
                f = path / name
                if f.exists() and (ev := json.loads(f.read_text())).get("episodes"):
                    evals[policy] = ev
            key = (cfg["env"], cfg["method"], cfg["seed"])
            if evals and key not in out:
                out[key] = Run(*key, path, int(cfg["steps"]), evals)
    return sorted(out.values(), key=lambda r: (r.env, r.method, r.seed))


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


def cell(runs: list[Run], statistic: str, policy: str) -> dict | None:
    """One (env, method) cell from its runs, or None if none has ``policy``'s evaluation."""
    # random's one evaluation (eval.json, uniform actions) stands for every policy.
    pick = lambda r: r.evals.get("greedy" if r.method == "random" else policy)  # noqa: E731
    chosen = [(r, pick(r)) for r in runs if pick(r) is not None]
    if not chosen:
        return None
    out = pool([{"n": ev["episodes"], **ev[statistic]} for _, ev in chosen])
    out["runs"] = [str(r.path) for r, _ in chosen]
    if all("success_rate" in ev for _, ev in chosen):
        n = sum(ev["episodes"] for _, ev in chosen)
        out["success_rate"] = sum(ev["success_rate"] * ev["episodes"] for _, ev in chosen) / n
    return out


@dataclasses.dataclass(frozen=True)
class Table:
    """A rendered comparison: ``cells[method][env]`` (None: no run) beside the paper's."""

    name: str
    title: str
    envs: tuple[str, ...]
    methods: tuple[str, ...]
    cells: dict
    paper: dict
    notes: tuple[str, ...] = ()

    def markdown(self) -> str:
        head = "| method | " + " | ".join(f"{e}: ours | {e}: paper" for e in self.envs) + " |"
        lines = [f"## {self.title}", "", head, "|---" * (1 + 2 * len(self.envs)) + "|"]
        for m in self.methods:
            row = [LABELS[m]]
            for e in self.envs:
                row += [_fmt_cell(self.cells[m][e]), _fmt_paper(self.paper.get(e, {}).get(m))]
            lines.append("| " + " | ".join(row) + " |")
        lines += ["", *self.notes]
        return "\n".join(lines) + "\n"

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"paper": self.paper}


def _num(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 100 else f"{x:.0f}"


def _fmt_cell(c: dict | None) -> str:
    if c is None:
        return "no run"
    text = f"{_num(c['mean'])} +- {_num(c['std'])}"
    if "success_rate" in c:
        text += f", {c['success_rate']:.0%} successes"
    spread = "" if c["seed_mean_std"] is None else f"; seed means sd {_num(c['seed_mean_std'])}"
    return f"{text} ({c['seeds']} seed{'s' if c['seeds'] > 1 else ''}{spread})"


def _fmt_paper(p: tuple | None) -> str:
    if p is None:
        return "-"
    return _num(p[0]) if p[1] is None else f"{_num(p[0])} +- {_num(p[1])}"


def _grid(runs: list[Run], envs, policy: str, steps: int | None) -> dict:
    cells = {}
    for m in METHODS:
        cells[m] = {}
        for e in envs:
            here = [r for r in runs if (r.env, r.method) == (e, m)]
            here = [r for r in here if steps is None or r.steps == steps]
            cells[m][e] = cell(here, STATISTIC[e], policy)
    return cells


def _notes(policy: str, steps: int | None) -> tuple[str, ...]:
    budget = "any budget" if steps is None else f"{steps:,} training steps"
    return (
        f"Ours: {policy} test episodes, runs at {budget}; mean +- std over the pooled episodes of "
        "every seed (the paper's reading), with the number of seeds and the std of the per-seed "
        "means. Random action: uniform random actions, one evaluation per seed.",
    )


def table1(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 1: ViZDoom, native reward."""
    return Table(
        "table1",
        "Table 1: ViZDoom tasks, native reward (1000 test episodes per seed)",
        ENVS_T1,
        METHODS,
        _grid(runs, ENVS_T1, policy, steps),
        {e: PAPER[e] for e in ENVS_T1},
        _notes(policy, steps),
    )


def table2(runs: list[Run], policy: str = "greedy", steps: int | None = 1_000_000) -> Table:
    """The paper's Table 2: PyBullet tasks; loc's native return, reach's outcome (+1/-1)."""
    return Table(
        "table2",
        "Table 2: PyBullet tasks: loc native return, reach outcome (+1 success, -1 failure)",
        ENVS_T2,
        METHODS,
        _grid(runs, ENVS_T2, policy, steps),
        {e: PAPER[e] for e in ENVS_T2},
        _notes(policy, steps),
    )


BUILDERS = {"table1": table1, "table2": table2}
