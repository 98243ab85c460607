"""Our trainer beside its peers (``make bench-peers``): throughput and the score at equal wall
time per task and peer, each as a ratio to the run of ours it is compared with.

Place in the data flow: ``results/peers/<task>/<peer>-<part>.json`` -> ``bench_peers.json``
(``experiments.bench.peers.merge``) -> :func:`markdown` (``make tables`` writes it to
``results/peers.md``, and the README's block of the same name).
"""

from __future__ import annotations

import json
from pathlib import Path

from experiments.bench import peers as bench_peers
from experiments.reports import tables

PATH = Path(__file__).resolve().parents[2] / "results" / "bench_peers.json"
SLOWED = 0.1  # a part's end probe this share over its start one is reported
OURS = {"ours_vrbfn": "`vrbfn`", "ours_cnn": "`cnn`"}
SHORT = {
    "sample_factory": "Sample Factory",
    "sb3_our_cnn": "SB3 with the paper's CNN",
    "sb3_cnn_policy": "SB3's `CnnPolicy`",
}


def _ratios(merged: dict, task: str, peer: str, key: str) -> str:
    """``"0.41x `vrbfn`, 0.95x `cnn`"``: the peer's ``key`` ratio to each of ours it has."""
    out = []
    for pair, row in merged["ratios"].get(task, {}).items():
        name, ours = pair.split("/")
        if name == peer and key in row:
            value = row[key]
            out.append(f"{value:.2f}x {OURS[ours]}" if value is not None else f"n/a {OURS[ours]}")
    return ", ".join(out) or "-"


def _wall_cell(w: dict | None) -> str:
    """The return, its interval, the steps and the training's minutes; how the steps were
    planned where the throughput's plan missed, or that it missed where none replaced it."""
    if w is None:
        return "no run"
    s = w["native_return"]
    low, high = (tables._num(v) for v in s["ci95"])
    cell = (
        f"**{tables._num(s['mean'])}** [{low}, {high}] after {w['steps']:,} steps in "
        f"{w['train_wall_s'] / 60:.0f} min"
    )
    tolerance, minutes = w.get("tolerance", bench_peers.TOLERANCE), w["planned_minutes"]
    off = bench_peers.off_plan(w["train_wall_s"], minutes, tolerance)
    missed = f"over {tolerance * 100:.0f} % off the planned {minutes:.0f} min"
    if first := w.get("first_plan"):
        gave = (
            f" and scored {tables._num(first['native_return']['mean'])}"
            if "native_return" in first
            else ""
        )
        cell += (
            f" (planned from its own speed: the throughput's plan, {first['steps']:,} steps, "
            f"took {first['train_wall_s'] / 60:.0f} min{gave}"
            + (f"; still {missed})" if off else ")")
        )
    elif off:
        cell += f" ({missed})"
    return cell + _slowed(w.get("cpu_probe_s"))


def _slowed(probe: dict | None) -> str:
    """Where the host ran a fixed workload over ``SLOWED`` slower at a part's end than at its
    start, by how much: a shared host can slow within the hour, and equal wall time is then
    not equal work."""
    if not probe or probe["end"] <= probe["start"] * (1 + SLOWED):
        return ""
    pct = (probe["end"] / probe["start"] - 1) * 100
    return (
        f" (the host {pct:.0f} % slower at its end: a fixed workload took "
        f"{probe['start']:.3f} s at its start, {probe['end']:.3f} s at its end)"
    )


def _load(path: Path) -> dict | None:
    """The merged parts, or None while ``bench_peers.json`` has none in this layout."""
    if not path.exists():
        return None
    merged = json.loads(path.read_text())
    return merged if "tasks" in merged else None


def _when(merged: dict, task: str) -> str:
    """``"bc1bcd7a, 2026-12-23 and 2026-12-24"``: the machine types and dates of a task's parts.
    Each task's ratios are within one type, but two tasks may have been timed on two types."""
    types, dates = set(), set()
    for parts in merged["tasks"][task].values():
        for p in parts.values():
            types.add(tables.machine_id(p["record"]["machine"]["type"]))
            dates.add(p["record"]["date"][:10])
    return f"{', '.join(sorted(types))}, {' and '.join(sorted(dates))}"


def _peer_clause(merged: dict, task: str, peer: str) -> str:
    """``"Sample Factory 0.35x `vrbfn`, 0.91x `cnn`"`` (and its return ratios), or ``""``."""
    tp, sc = (_ratios(merged, task, peer, k) for k in ("steps_per_s", "score"))
    if tp == "-" and sc == "-":
        return ""
    return f"{SHORT[peer]} {tp}" + ("" if sc == "-" else f" (return at equal wall time: {sc})")


def line(path: Path = PATH) -> str:
    """The README's short form: per task, our steps/s, then each peer's ratios to ours (steps/s,
    and the return at equal wall time once both have run), in sentences; "" when nothing ran."""
    merged = _load(path)
    if merged is None:
        return ""
    out = []
    for task, peers in sorted(merged["tasks"].items()):
        ours = [
            f"{OURS[p]} {peers[p]['throughput']['steps_per_s']:,.0f}"
            for p in OURS
            if "throughput" in peers.get(p, {})
        ]
        theirs = [c for peer in SHORT if (c := _peer_clause(merged, task, peer))]
        text = f"on {task} ({_when(merged, task)})"
        text += f", ours at {' and '.join(ours)} agent steps/s" if ours else ""
        if theirs:
            text += "; the peers as multiples of ours: " + "; ".join(theirs)
        if ours or theirs:
            out.append(text)
    return "Whole commands on the same 2 cores (`make bench-peers`): " + ". And ".join(out) + "."


def _standing(peer: dict, ours: dict) -> str:
    """Where the peer's test return stands against ours by their 95 % intervals: "ahead of" or
    "behind" where the intervals are apart, "level with" where they overlap."""
    (p_low, p_high), (o_low, o_high) = peer["ci95"], ours["ci95"]
    return "ahead of" if p_low > o_high else "behind" if p_high < o_low else "level with"


def verdict(path: Path = PATH) -> str:
    """The answer in plain words: whether ours steps faster than every peer, and where each
    peer's return at equal wall time stands against each of ours it is compared with, by the
    intervals; "" when nothing ran."""
    merged = _load(path)
    if merged is None:
        return ""
    quicker = [
        f"{SHORT[pair.split('/')[0]]} on {task} (against {OURS[pair.split('/')[1]]})"
        for task, pairs in sorted(merged["ratios"].items())
        for pair, row in pairs.items()
        if row.get("steps_per_s") is not None and row["steps_per_s"] >= 1
    ]
    out = [
        "Ours takes more agent steps a second than each peer on every task."
        if not quicker
        else "A peer steps at least as fast as ours: " + ", ".join(quicker) + "."
    ]
    standings = []
    for peer, name in SHORT.items():
        clauses = []
        for ours, ours_name in OURS.items():
            by = {}
            for task, pairs in sorted(merged["ratios"].items()):
                if "score" not in pairs.get(f"{peer}/{ours}", {}):
                    continue
                walls = [merged["tasks"][task][p]["wall"]["native_return"] for p in (peer, ours)]
                by.setdefault(_standing(*walls), []).append(task)
            clauses += [f"{s} {ours_name} on {' and '.join(t)}" for s, t in by.items()]
        if clauses:
            standings.append(f"{name} is {', '.join(clauses)}")
    if standings:
        out.append(
            "At equal wall time, by the 95 % intervals of the test returns (apart, or "
            "overlapping: level): " + "; ".join(standings) + "."
        )
    return " ".join(out)


def markdown(path: Path = PATH) -> str:
    """The table, or ``""`` while ``bench_peers.json`` has no part in this layout."""
    merged = _load(path)
    if merged is None:
        return ""
    rows = []
    for task, peers in sorted(merged["tasks"].items()):
        for peer in merged["peers"]:
            parts = peers.get(peer)
            if not parts:
                continue
            tp = parts.get("throughput")
            sps = f"{tp['steps_per_s']:,.0f}" if tp else "no run"
            rows.append(
                f"| {task} | {merged['peers'][peer]} | {sps} | "
                f"{_ratios(merged, task, peer, 'steps_per_s')} | "
                f"{_wall_cell(parts.get('wall'))} | {_ratios(merged, task, peer, 'score')} |"
            )
    when = "; ".join(f"{task}: {_when(merged, task)}" for task in sorted(merged["tasks"]))
    return "\n".join(
        [
            "Whole commands on the same 2 cores, one at a time (`make bench-peers`; "
            f"{when}). Throughput: agent steps "
            "per second over a 200,000-step training command, start-up included. Equal wall "
            "time: each trains for the steps its throughput gives in 30 min (planned once more, "
            f"from its own speed, where that training missed 30 min by over "
            f"{bench_peers.TOLERANCE * 100:.0f} %), then 100 "
            "greedy test episodes, their mean native return and its normal 95 % interval. "
            "Ratios: the "
            "peer's figure over ours, on one machine type.",
            "",
            "| task | peer | steps/s | against ours | return at equal wall time | against ours |",
            "|---|---|---|---|---|---|",
            *rows,
        ]
    )
