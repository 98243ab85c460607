"""The JAX-native agent's results (``experiments/jax_native.py``): the test returns per MinAtar
game and encoder, with intervals over seeds, beside gymnax's published returns; and the speed
of its compiled loop against host stepping, from ``bench_<game>.json``.

Place in the data flow: ``results/native/<game>/<encoder>/seeds<a>-<b>/result.json`` ->
:func:`cells` -> :func:`markdown` (``make tables`` writes it to ``results/native.md``, and the
README's block of the same name).
"""

from __future__ import annotations

import json
from pathlib import Path

from experiments.reports import stats, tables

ROOT = Path(__file__).resolve().parents[2] / "results" / "native"
GAMES = ("asterix", "breakout", "freeway", "space_invaders")
ENCODERS = {"vrbfn": "VRBFN features", "cnn": "the paper's CNN", "symbolic": "symbols, MLP"}


def cells(root: Path = ROOT) -> dict[tuple[str, str, int], dict]:
    """``(game, encoder, env steps per seed) -> {"means": per-seed test means, "result"}``."""
    out: dict = {}
    for path in sorted(root.glob("*/*/seeds*/result.json")):
        r = json.loads(path.read_text())
        game, encoder = r["config"]["game"], r["config"]["encoder"]
        cell = out.setdefault((game, encoder, r["env_steps_per_seed"]), {"means": [], "runs": []})
        cell["means"] += [s["mean"] for s in r["test"]["per_seed"].values()]
        cell["runs"].append(r)
    return out


def _cell(c: dict | None) -> str:
    if c is None:
        return "no run"
    ci, n = stats.seed_interval(c["means"]), len(c["means"])
    if ci is None:
        return f"{tables._num(c['means'][0])} (1 seed)"
    low, high = tables._num(ci["low"]), tables._num(ci["high"])
    return f"**{tables._num(ci['mean'])}** [{low}, {high}] ({n} seeds)"


def _speed(root: Path) -> list[str]:
    lines = []
    for path in sorted(root.glob("bench_*.json")):
        b = json.loads(path.read_text())
        rec = b["record"]
        rows = [
            f"| {ENCODERS[e]} | {v['compiled_steps_per_s']:,.0f} | {v['host_steps_per_s']:,.0f} "
            f"| {v['ratio']:.2f}x |"
            for e, v in b["encoders"].items()
        ]
        lines += [
            "",
            f"Speed on {b['game']}, one seed, {b['num_envs']} envs x {b['rollout']} steps an "
            f"update, {b['updates']} updates after a warm-up (`{rec['command']}`, "
            f"{rec['date'][:10]}, {tables.machine_id(rec['machine']['type'])}, "
            f"{', '.join(b['devices'])}): env steps per second of training.",
            "",
            "| encoder | compiled whole | stepped from the host | compiled / host |",
            "|---|---|---|---|",
            *rows,
        ]
    return lines


def speed_line(root: Path = ROOT) -> str:
    """Each benchmark's compiled / host ratios in a sentence (the README's short form)."""
    out = []
    for path in sorted(root.glob("bench_*.json")):
        b = json.loads(path.read_text())
        rec = b["record"]
        ratios = ", ".join(
            f"{ENCODERS[e]} {v['ratio']:.2f}x ({v['compiled_steps_per_s']:,.0f} against "
            f"{v['host_steps_per_s']:,.0f} env-steps/s)"
            for e, v in b["encoders"].items()
        )
        out.append(
            f"Compiled whole against stepped from the host, on {b['game']} (`{rec['command']}`, "
            f"{rec['date'][:10]}, {tables.machine_id(rec['machine']['type'])}): {ratios}."
        )
    return " ".join(out)


def markdown(root: Path = ROOT, speed: str = "tables") -> str:
    """The returns table per budget, then the speed as tables (``speed="tables"``) or as
    :func:`speed_line`'s sentence (``"line"``); "" when nothing has run."""
    found = cells(root)
    if not found:
        return ""
    lines = []
    for steps in sorted({k[2] for k in found}):
        runs = [r for (_, _, s), c in found.items() if s == steps for r in c["runs"]]
        rec = runs[0]["record"]
        lines += [
            f"Test returns after {steps:,} env steps a seed: the seeds' mean of "
            f"{runs[0]['test']['episodes_per_seed']} sampled test episodes each, with its 95 % "
            "bootstrap interval over seeds (rliable); gymnax's published returns are after "
            f"10M steps. One command a (game, encoder), as `{rec['command']}` "
            f"({rec['date'][:10]}, {tables.machine_id(rec['machine']['type'])}); each "
            "`result.json` has its record.",
            "",
            "| game | " + " | ".join(ENCODERS.values()) + " | gymnax, 10M steps |",
            "|---|" + "---|" * (len(ENCODERS) + 1),
        ]
        for game in GAMES:
            row = [_cell(found.get((game, e, steps))) for e in ENCODERS]
            published = next(
                (r["gymnax_published"] for r in runs if r["config"]["game"] == game), "-"
            )
            lines.append(f"| {game} | " + " | ".join(row) + f" | {published} |")
        lines.append("")
    tail = _speed(root) if speed == "tables" else ["", speed_line(root)]
    return "\n".join(lines + tail).strip() + "\n"
