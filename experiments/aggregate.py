"""Turn run directories into the paper's tables: ``results/table1.md`` (and ``.json``), ...

    python -m experiments.aggregate                       # the runs committed under results/
    python -m experiments.aggregate --roots results runs  # and your own (results/ wins a tie)

Each cell pools every seed found under ``<root>/<env>/<method>/seed<k>/`` at the given training
budget (see ``experiments/tables.py`` for how), beside the paper's number; a cell with no run
says so. Writes ``<out>/<table>.md`` and ``<out>/<table>.json`` for each table, with the
command, commit and date.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

from experiments import tables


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


def build(cfg: AggregateConfig, argv: list[str]) -> list[Path]:
    from vrbfn_jax import rundir

    runs = tables.find_runs(cfg.roots)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = {
        "command": " ".join(["python -m experiments.aggregate", *argv]),
        "commit": rundir._git_commit(),
        "date": time.strftime("%Y-%m-%d"),
    }
    suffix = "" if cfg.policy == "greedy" else f"_{cfg.policy}"
    written = []
    for name in cfg.tables:
        table = tables.BUILDERS[name](runs, cfg.policy, cfg.steps or None)
        md = out / f"{name}{suffix}.md"
        md.write_text(
            table.markdown() + f"\nMade by `{stamp['command']}` at `{stamp['commit']}` on "
            f"{stamp['date']} from {len(runs)} run directories.\n"
        )
        js = out / f"{name}{suffix}.json"
        js.write_text(json.dumps({**stamp, **table.to_json()}, indent=2, default=str) + "\n")
        written += [md, js]
    return written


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
