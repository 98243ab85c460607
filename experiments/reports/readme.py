"""The README's generated blocks: every result table, figure and figure-bearing sentence in
``README.md`` is written here from the committed files (``results/*.json``, the benchmarks'
JSON), between cog markers, so that its numbers cannot drift from the results.

``make tables`` rewrites the blocks (``cog -r README.md``, after the tables); a fast test
(``tests/test_readme.py``) renders them from the committed files and fails on a stale one. Each
function returns Markdown; none reads a run directory, only the tables that ``make tables``
made from them, so a block changes exactly when a committed table does.
"""

from __future__ import annotations

import json
from pathlib import Path

from experiments.reports import figures, native, peers, tables

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "results"

# The paper's methods and ours beyond it, in the README's order; the VRBFN variants apart.
GLANCE_ROWS = ("vrbfn", "cnn", "cnn_auto", "cnn_rdm", "auto", "resnet", "random", "vrbfn_learned")
VARIANT_ROWS = (
    "vrbfn",
    "vrbfn_learned",
    "vrbfn-trainable_ppo",
    "vrbfn-prune0.01",
    "vrbfn-regenerate0.01",
)
BASELINES = ("cnn", "cnn_auto", "cnn_rdm", "auto")
BACKFILL_NOTE = (
    f"{tables.BACKFILLED}: a cell with a seed whose record was filled in afterwards (no wall "
    "time or dirty flag; `results/README.md`)."
)


def _load(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())


_num = tables._num


def _ci(c: dict | None, bold: bool = True) -> str:
    """A cell as the seeds' mean with its interval and seed count: ``**m** [lo, hi] (n)``."""
    if c is None:
        return "no run"
    mark = f" {tables.BACKFILLED}" if c.get("backfilled") else ""
    seeds = f"{c['seeds']} seed{'s' * (c['seeds'] > 1)}{mark}"
    ci = c.get("seed_ci")
    mean = _num(ci["mean"] if ci else c["mean"])
    head = f"**{mean}**" if bold else mean
    if not ci:
        return f"{head} ({seeds})"
    return f"{head} [{_num(ci['low'])}, {_num(ci['high'])}] ({seeds})"


def _paper(t: dict, row: str, col: str) -> str:
    p = (t["paper"].get(row) or {}).get(col)
    return "-" if p is None else _num(p[0])


def _label(t: dict, row: str) -> str:
    return t["row_labels"][t["rows"].index(row)]


def glance(policy: str = "greedy") -> str:
    """Tables 1 and 2 in one: each method on each task, ours (the mean of the per-seed means,
    its 95 % interval over seeds, the seed count) beside the paper's mean."""
    suffix = "" if policy == "greedy" else f"_{policy}"
    t1, t2 = _load(f"table1{suffix}"), _load(f"table2{suffix}")
    cols = [(t1, c) for c in t1["columns"]] + [(t2, c) for c in t2["columns"]]
    head = "| method | " + " | ".join(c for _, c in cols) + " |"
    lines = [head, "|---" * (len(cols) + 1) + "|"]
    marked = False
    for row in GLANCE_ROWS:
        if row not in t1["rows"] and row not in t2["rows"]:
            continue
        label = _label(t1 if row in t1["rows"] else t2, row)
        cells = []
        for t, c in cols:
            cell = (t["cells"].get(row) or {}).get(c)
            marked |= bool(cell and cell.get("backfilled"))
            paper = _paper(t, row, c)
            cells.append(_ci(cell) + ("" if paper == "-" else f"; paper {paper}"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"{policy.capitalize()} test episodes, 1000 per seed at 1M training steps; reach: the "
        "outcome, +1 a success and -1 a failure; the others the native return. Ours: the mean of "
        "the per-seed means, in bold, its 95 % stratified bootstrap interval over seeds "
        "(rliable) and the seed count; a cell of one seed has no interval. "
        f"[`results/table1{suffix}.md`](results/table1{suffix}.md) and "
        f"[`results/table2{suffix}.md`](results/table2{suffix}.md) add the pooled episodes' "
        "mean +- std (the paper's reading) and the machine types.",
    ]
    if marked:
        lines[-1] += f" {BACKFILL_NOTE}"
    return "\n".join(lines)


def _apart(a: dict, b: dict) -> str:
    """How two cells' intervals stand: ``apart`` or ``overlapping``."""
    ai, bi = a.get("seed_ci"), b.get("seed_ci")
    if not ai or not bi:
        return "one seed, no interval"
    disjoint = ai["low"] > bi["high"] or bi["low"] > ai["high"]
    return "intervals apart" if disjoint else "intervals overlapping"


def _versus(t: dict, task: str, ref: str, other: str) -> str | None:
    a, b = (t["cells"].get(ref) or {}).get(task), (t["cells"].get(other) or {}).get(task)
    if not a or not b:
        return None
    ma = (a.get("seed_ci") or {"mean": a["mean"]})["mean"]
    mb = (b.get("seed_ci") or {"mean": b["mean"]})["mean"]
    word = "ahead of" if ma > mb else "behind"
    name = "random actions" if other == "random" else _label(t, other)
    return f"{word} {name} ({_num(ma)} against {_num(mb)}, {_apart(a, b)})"


def claim1() -> str:
    """The paper's first claim, task by task and across the ViZDoom tasks."""
    t, x = _load("table1"), _load("table1_across")
    lines = [
        "**Claim 1, VRBFN beats the other extractors on the ViZDoom tasks (Table 1): in part.** "
        "VRBFN's seeds' mean against each baseline's:"
    ]
    for task in t["columns"]:
        said = [v for m in BASELINES if (v := _versus(t, task, "vrbfn", m))]
        lines.append(f"- {task}: " + "; ".join(said) + ".")
    across = []
    for m in BASELINES:
        c = x["cells"].get(m)
        if c and c.get("p_reference_better"):
            p = c["p_reference_better"]
            across.append(f"{_label(x, m)} {p['value']:.2f} [{p['low']:.2f}, {p['high']:.2f}]")
    lines.append(
        "- across the three tasks, the probability that a VRBFN run beats a run of each: "
        + ", ".join(across)
        + "."
    )
    return "\n".join(lines)


def claim2() -> str:
    """The paper's second claim: how much of Table 3 has a study."""
    t = _load("table3")
    have = {m: [c for c in t["columns"] if (t["cells"].get(m) or {}).get(c)] for m in t["rows"]}
    pairs = sum(len(v) for v in have.values())
    full = len(t["rows"]) * len(t["columns"])
    seeds = max((c["seeds"] for row in t["cells"].values() for c in row.values() if c), default=0)
    r = _load("table3_robustness")
    col = r["columns"][0]
    kept = [
        f"{_label(r, m)} {_robust(c)}"
        + (f", paper {_num(p[0])}" if (p := r["paper"][m][col]) else "")
        for m in r["rows"]
        if (c := r["cells"][m][col])["values"] or c["n_a"]
    ]
    return (
        "**Claim 2, VRBFN is the extractor most robust to frames rendered at another size "
        f"(Table 3): open.** {pairs} of its {full} (method, task) pairs have a study, at "
        f"{seeds} seed{'s' * (seeds > 1)} at most ([`results/table3.md`](results/table3.md)). "
        "So far, the share of its margin over random actions that each keeps at 320 x 240, "
        "over its studies, beside the paper's (its Tables 1 and 3, over its three tasks): "
        f"{'; '.join(kept)} "
        "([`results/table3_robustness.md`](results/table3_robustness.md))."
    )


def _robust(c: dict) -> str:
    """A robustness cell in a sentence: the mean over studies, its interval, the count."""
    n, ci = len(c["values"]), c["ci"]
    if ci:
        return f"{_num(ci['mean'])} [{_num(ci['low'])}, {_num(ci['high'])}] ({n} studies)"
    return f"{_num(c['values'][0])} (1 study)" if n else "n/a"


def claim3() -> str:
    """The paper's third claim, task by task: VRBFN against each baseline and random actions,
    the CNNs against random actions (the paper's "fail"), then across both tasks."""
    t = _load("table2")
    lines = [
        "**Claim 3, fixed extractors learn the PyBullet tasks where the CNNs fail (Table 2): "
        "open.** The seeds' means, task by task "
        "([`results/table2.md`](results/table2.md)):"
    ]
    for task in t["columns"]:
        said = [v for m in (*BASELINES, "random") if (v := _versus(t, task, "vrbfn", m))]
        cnns = [
            f"{_label(t, m)} {v}"
            for m in ("cnn", "cnn_auto")
            if (v := _versus(t, task, m, "random"))
        ]
        missing = [_label(t, m) for m in BASELINES if not (t["cells"].get(m) or {}).get(task)]
        text = f"VRBFN {'; '.join(said)}." if said else "VRBFN has no run yet."
        if cnns:
            text += " The CNNs: " + "; ".join(cnns) + "."
        if missing:
            text += f" No run yet: {', '.join(missing)}."
        paper = [f"{_label(t, m)} {_paper(t, m, task)}" for m in ("vrbfn", *BASELINES)]
        text += f" The paper: {', '.join(paper)}."
        lines.append(f"- {task}: {text}")
    x = _load("table2_across")
    across = [
        f"{_label(x, m)} {p['value']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"
        for m in x["rows"]
        if m != "vrbfn" and (p := x["cells"][m].get("p_reference_better"))
    ]
    lines.append(
        "- across both tasks, the probability that a VRBFN run beats a run of each: "
        f"{', '.join(across)}."
        if across
        else "- across both tasks: no baseline has two seeds on both yet, so no figure."
    )
    return "\n".join(lines)


def across() -> str:
    """Table 1 across its tasks: each method's interquartile mean and P(VRBFN > it)."""
    x = _load("table1_across")
    lines = [
        "| method | IQM of normalised scores | P(VRBFN > it) | seeds per task |",
        "|---|---|---|---|",
    ]
    for row in x["rows"]:
        c = x["cells"][row]
        if c is None or figures.variant_of_vrbfn(row):
            continue
        q, p = c["iqm"], c.get("p_reference_better")
        prob = "-" if not p else f"{p['value']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"
        iqm = f"{q['value']:.2f} [{q['low']:.2f}, {q['high']:.2f}]"
        seeds = f"{c['seeds']} {tables.BACKFILLED}" if c.get("backfilled") else c["seeds"]
        lines.append(f"| {_label(x, row)} | {iqm} | {prob} | {seeds} |")
    lines += [
        "",
        "Normalised so that 0 is the paper's random agent and 1 its VRBFN; greedy test "
        "episodes; 95 % stratified bootstrap intervals ("
        "[`results/table1_across.md`](results/table1_across.md)). " + BACKFILL_NOTE,
    ]
    return "\n".join(lines)


def variants() -> str:
    """The VRBFN variants beside the fixed fields: per task, across, and speed."""
    t, x, bench = _load("table1"), _load("table1_across"), _load("bench_methods")
    speed = {m: v.get("ratio_to_vrbfn") for m, v in bench["methods"].items()}
    lines = [
        "| variant | " + " | ".join(t["columns"]) + " | across: IQM | P(fixed beats it) | speed |",
        "|---" * (len(t["columns"]) + 4) + "|",
    ]
    for row in VARIANT_ROWS:
        if row not in t["rows"]:
            continue
        cells = [_ci((t["cells"].get(row) or {}).get(c), bold=False) for c in t["columns"]]
        a = x["cells"].get(row)
        iqm = (
            "-"
            if not a
            else f"{a['iqm']['value']:.2f} [{a['iqm']['low']:.2f}, {a['iqm']['high']:.2f}]"
        )
        p = (a or {}).get("p_reference_better")
        prob = "-" if not p else f"{p['value']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"
        ratio = speed.get(row)
        fast = "not measured" if ratio is None else f"{ratio:.2f}x"
        lines.append(f"| {_label(t, row)} | " + " | ".join(cells) + f" | {iqm} | {prob} | {fast} |")
    lines += [
        "",
        "Seeds' means with 95 % bootstrap intervals (greedy); across: the interquartile mean of "
        "normalised scores and the probability that a fixed VRBFN run beats a run of the "
        "variant; speed: end-to-end env-steps/s as a ratio to `vrbfn` in one `make bench` run "
        f"(`results/bench_methods.json`, {bench['record']['date'][:10]}, "
        f"{tables.machine_id(bench['record']['machine']['type'])}).",
    ]
    return "\n".join(lines)


def speed() -> str:
    """The benchmarks: each method against vrbfn, and the pipeline's modes."""
    bm, bt = _load("bench_methods"), _load("bench_train")
    base = bm["methods"]["vrbfn"]["end_to_end_steps_per_s"]
    rows = [
        f"| `{m}` | {v['end_to_end_steps_per_s']:,.0f} | {v['ratio_to_vrbfn']:.2f}x |"
        for m, v in bm["methods"].items()
    ]
    lines = [
        "| method (hgs) | env-steps/s | against `vrbfn` |",
        "|---|---|---|",
        *rows,
        "",
        f"`make bench`'s `bench_methods`: {bm['settings']['steps']:,} steps each, `vrbfn` at "
        f"{base:,.0f} env-steps/s in the same run "
        f"(`results/bench_methods.json`, {bm['record']['date'][:10]}, "
        f"{tables.machine_id(bm['record']['machine']['type'])}). " + _train_line(bt),
    ]
    return "\n".join(lines)


def _train_line(bt: dict) -> str:
    return (
        f"The whole pipeline on hgs (`results/bench_train.json`, "
        f"{bt['record']['date'][:10]}, {tables.machine_id(bt['record']['machine']['type'])}): "
        f"{bt['end_to_end_steps_per_s']:,.0f} env-steps/s in the default mode, "
        f"x{bt['default_to_unpinned']:.3f} the unpinned one; `--actors 2` "
        f"x{bt['actors_to_default']:.3f} the default, and with `--vrbfn.tile 8` "
        f"x{bt['actors_tiled_to_default']:.3f}; the default at "
        f"{bt['ratio_to_bare_engine']:.3f} of the bare engine's steps/s."
    )


def peers_block() -> str:
    """Our trainer beside Sample Factory and SB3 (``results/bench_peers.json``) in sentences,
    the table left to ``results/peers.md``; or why there is none."""
    text = peers.line()
    if not text:
        return "No run of `make bench-peers` is committed yet."
    return f"{text} {peers.verdict()} Each part's figures: [`results/peers.md`](results/peers.md)."


def native_agent() -> str:
    """The JAX-native agent's returns and speed (``results/native/``), or why there are none."""
    return native.markdown(speed="line").strip() or (
        "No run of `experiments/jax_native.py` is committed yet (`results/native/`)."
    )


def figure(path: str, alt: str) -> str:
    """A committed figure, refused if it is not there."""
    if not (ROOT / path).is_file():
        raise FileNotFoundError(f"{path}: no such figure; run make tables")
    return f"![{alt}]({path})"
