"""``make tables``: the paper's tables and figures from run directories, beside its numbers.

    python -m experiments.aggregate                       # the runs committed under results/
    python -m experiments.aggregate --roots results runs  # and your own (results/ wins a tie)

Each cell pools every seed found under ``<root>/<env>/<method>/seed<k>/`` at the given training
budget (see ``experiments/tables.py`` for how), beside the paper's number; a cell with no run
(or no study) says so. Tables 1 and 2 read ``eval.json``; Tables 3 to 5 the studies'
``study_<name>.json``. Writes ``<out>/tables.md`` (every table), ``<out>/<table>.md`` and
``<out>/<table>.json`` (with the command and commit), and ``<out>/figures/`` (training curves,
noise curves). The same runs and commit give the same files.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from experiments.reports import figures, native, peers, tables


@dataclasses.dataclass(frozen=True)
class AggregateConfig:
    roots: tuple[str, ...] = ("results",)
    """Folders holding run directories, searched in this order."""
    out: str = "results"
    """Where the tables are written."""
    policy: str = "greedy"
    """Which test episodes: greedy (eval.json, the paper's) or sample (eval_sample.json)."""
    steps: int = 1_000_000
    """Only runs trained for this many steps are pooled (0: any budget)."""
    tables: tuple[str, ...] = tuple(tables.BUILDERS)
    """Which tables to build."""
    figures: bool = True
    """Also draw the training and noise curves into ``<out>/figures/``."""


def build(cfg: AggregateConfig, argv: list[str]) -> list[Path]:
    from vrbfn_jax import record

    runs = tables.find_runs(cfg.roots)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    # Tables are derived from their runs' records: the markdown names the command and the
    # commit only, so that the same runs rebuild it byte for byte; the JSON adds the machine.
    commit, dirty = record.code_version()
    stamp = {
        "command": " ".join(["python -m experiments.aggregate", *argv]),
        "commit": commit + ("-dirty" if dirty else ""),
        "machine": record.machine(),  # in the JSON only: the markdown stays the same anywhere
    }
    suffix = "" if cfg.policy == "greedy" else f"_{cfg.policy}"
    made = f"Made by `{stamp['command']}` at `{stamp['commit']}` from {len(runs)} run directories."
    written, parts = [], []
    for name in cfg.tables:
        table = tables.BUILDERS[name](runs, cfg.policy, cfg.steps or None)
        md = out / f"{name}{suffix}.md"
        md.write_text(table.markdown() + f"\n{made}\n")
        js = out / f"{name}{suffix}.json"
        js.write_text(json.dumps({**stamp, **table.to_json()}, indent=2, default=str) + "\n")
        written += [md, js]
        parts.append(table.markdown())
    if cfg.policy == "greedy" and (text := native.markdown()):
        written.append(out / "native.md")
        written[-1].write_text(f"# The JAX-native agent on MinAtar\n\n{text}\n{made}\n")
    if cfg.policy == "greedy" and (text := peers.markdown()):
        written.append(out / "peers.md")
        written[-1].write_text(f"# Our trainer beside its peers\n\n{text}\n{made}\n")
    figs = (
        figures.build(_budget(runs, cfg.steps), out / "figures", cfg.policy) if cfg.figures else []
    )
    index = out / f"tables{suffix}.md"
    links = "".join(f"- [{p.name}](figures/{p.name})\n" for p in figs)
    index.write_text(
        "# The paper's tables, ours beside its numbers\n\n"
        + "\n".join(parts)
        + (f"\n## Figures\n\n{links}" if links else "")
        + f"\n{made}\n"
    )
    return [index, *written, *figs]


def _budget(runs, steps: int):
    return [r for r in runs if not steps or r.steps == steps]


def main(argv: list[str] | None = None) -> int:
    import tyro

    argv = sys.argv[1:] if argv is None else argv
    cfg = tyro.cli(AggregateConfig, args=argv, description=__doc__)
    bad = [t for t in cfg.tables if t not in tables.BUILDERS] + (
        [cfg.policy] if cfg.policy not in ("greedy", "sample") else []
    )
    if bad:
        print(
            f"error: unknown {bad[0]!r}; tables: {', '.join(tables.BUILDERS)}; "
            "policies: greedy, sample",
            file=sys.stderr,
        )
        return 2
    for path in build(cfg, argv):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
