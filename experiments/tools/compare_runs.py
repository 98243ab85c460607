"""Whether two trees of run directories computed the same: a refactor's bit-identity check.

    python -m experiments.tools.compare_runs OLD_RUNS NEW_RUNS --out results/house/bit8.json
    python -m experiments.tools.compare_runs OLD_RUN_DIR NEW_RUN_DIR

For every run directory under OLD_RUNS (``<env>/<method>[-<label>]/seed<k>/``, under any
prefix such as ``a0/``) it compares the same path under NEW_RUNS: every column of metrics.csv
but the ones that time the machine (``rundir.TIMING_FIELDS``, and ``restarts``), row by row,
and the test episodes' statistics of ``eval.json`` where both have one. It names the commit
and machine type each side's ``config.json`` records, and writes the verdicts with their record.
Exit status 0 if every run agrees, 1 if one differs or is missing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vrbfn_jax import evaluate, record, rundir

IGNORED = (*rundir.TIMING_FIELDS, "restarts")


def _made(path: Path) -> dict:
    made = rundir.read_record(path).get("record", {})
    return {
        "commit": made.get("commit"),
        "dirty": made.get("dirty"),
        "machine_type": made.get("machine", {}).get("type"),
    }


def compare(old: Path, new: Path) -> dict:
    """The verdict on one run directory, ``old`` against ``new``."""
    if not (new / "metrics.csv").exists():
        return {"same": False, "why": "no run in the new tree"}
    a, b = rundir.read_metrics(old), rundir.read_metrics(new)
    differ = [
        f"update {x['update']}: {k}"
        for x, y in zip(a, b, strict=False)
        for k in x
        if k not in IGNORED and x[k] != y.get(k)
    ]
    out = {"rows": [len(a), len(b)], "first_differences": differ[:5]}
    ev_a, ev_b = evaluate.read_eval(old), evaluate.read_eval(new)
    if ev_a is not None and ev_b is not None:
        keys = [k for k in ev_a if k != "wall_s"]
        out["eval_same"] = all(ev_a[k] == ev_b.get(k) for k in keys)
    out["same"] = len(a) == len(b) and not differ and out.get("eval_same", True)
    out["old"], out["new"] = _made(old), _made(new)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    record.invoked("experiments.tools.compare_runs", argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    stamp = record.begin()
    if (args.old / "metrics.csv").exists():  # two run directories, not two trees of them
        runs = [args.old]
    else:
        runs = sorted(p.parent for p in args.old.rglob("metrics.csv") if "pretrained" not in str(p))
    verdicts = {
        str(r.relative_to(args.old)): compare(r, args.new / r.relative_to(args.old)) for r in runs
    }
    for name, v in verdicts.items():
        print(f"{name}: {'the same' if v['same'] else 'DIFFERENT'} ({v.get('rows', v.get('why'))})")
    if args.out:
        body = {
            "old": str(args.old),
            "new": str(args.new),
            "ignored_columns": list(IGNORED),
            "all_same": all(v["same"] for v in verdicts.values()),
            "runs": verdicts,
        }
        print(f"wrote {record.write_json(args.out, body, stamp)}")
    return 0 if verdicts and all(v["same"] for v in verdicts.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
