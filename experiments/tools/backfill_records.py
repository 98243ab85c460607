"""Gives the results made before ``vrbfn_jax.record`` existed a record, from what is known.

    python -m experiments.tools.backfill_records [--root results] [--check]

A JSON result without a ``"record"`` gets one built from what it and its run directory hold: a
run's ``config.json`` gives the ``python -m experiments.train`` command that repeats it (every
field that differs from the method's defaults spelled out), the commit it names, and its
machine; git gives that commit's date. Every field not recorded when the result was made is
listed in the record's ``filled_in_afterwards`` (with ``dirty`` and ``wall_s`` left null where
nothing tells them), so a reader can tell a record from a reconstruction. The old top-level
keys (``command``, ``commit``, ``date``, ``wall_s``, ``machine``) move into the record. A file
that has a record is left alone, so the command can run again. ``--check`` only lists the files
it would change (exit 1 if any).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from vrbfn_jax import config as C
from vrbfn_jax import record

# What was known of a machine that a file does not name (results/README.md, "CPU model"):
# every study committed without a machine ran on the 2-core Intel Xeon of this project.
STUDY_MACHINE = {"cpu": "Intel(R) Xeon(R) Processor", "cpu_count": 2}
OLD_KEYS = ("command", "commit", "date", "wall_s", "machine")


def _commit_date(commit: str | None) -> str | None:
    if not commit or commit == "unknown":
        return None
    try:
        out = subprocess.run(
            ["git", "show", "-s", "--format=%cI", commit.removesuffix("-dirty")],
            capture_output=True,
            text=True,
            check=True,
            cwd=record.ROOT,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


def _flags(saved: dict, base: dict, prefix: str = "") -> list[str]:
    """``--a.b value`` for every field of ``saved`` that differs from ``base``."""
    out = []
    for key, value in saved.items():
        if key in ("runs", "overwrite", "eval_policy") and not prefix:
            continue
        ref = base.get(key)
        if isinstance(value, dict) and isinstance(ref, dict):
            out += _flags(value, ref, f"{prefix}{key}.")
        elif value != ref:
            flag = f"--{prefix}{key}".replace("_", "-")
            if isinstance(value, bool):
                out.append(flag if value else flag.replace(f"--{prefix}", f"--{prefix}no-", 1))
            else:
                out += [flag, str(value)]
    return out


def train_command(saved: dict) -> str:
    """The ``python -m experiments.train`` command of a saved run config."""
    method = saved["method"]
    base = C.to_dict(C.defaults(method))
    lead = ["--env", saved["env"], "--method", method, "--seed", str(saved["seed"])]
    unused = set(C.SECTIONS.values()) - {C.SECTIONS.get(method), None}  # other methods' own
    skip = {"env", "method", "seed", *unused}
    rest = _flags({k: v for k, v in saved.items() if k not in skip}, base)
    return record.python_command("experiments.train", [*lead, *rest])


def _own_wall(name: str) -> bool:
    """Whether a file's top-level ``wall_s`` timed its whole command (benchmarks, studies, the
    random policy), not only its evaluation (``eval*.json``) or its pretraining call."""
    return not name.startswith(("eval", "losses", "config"))


def _reconstruct(name: str, data: dict, run_config: dict | None) -> dict:
    """A record for ``data`` (a JSON result without one), and the fields it had to fill in."""
    filled = []
    rec = {k: data.get(k) for k in OLD_KEYS}
    if not _own_wall(name):
        rec["wall_s"] = None
    if rec["command"] is None:
        saved = (run_config or {}).get("config", {})
        if {"env", "method", "seed"} <= set(saved):
            rec["command"] = train_command(saved)
        filled.append("command")
    rec["python"] = rec["command"]
    if rec["commit"] is None and run_config is not None:
        rec["commit"] = run_config.get("commit")
        filled.append("commit")
    rec["dirty"] = None  # no file made before the record says whether its tree was dirty
    filled.append("dirty")
    if rec["date"] is None:
        rec["date"] = _commit_date(rec["commit"])
        filled.append("date (the commit's)")
    if not rec["machine"] or not rec["machine"].get("cpu"):
        known = (run_config or {}).get("machine") or {}
        rec["machine"] = known if known.get("cpu") else dict(rec["machine"] or {})
        filled.append("machine (the run's)" if known.get("cpu") else "machine")
        if not rec["machine"].get("cpu") and "study" in data:
            rec["machine"] = {**rec["machine"], **STUDY_MACHINE}
            filled[-1] = "machine (results/README.md: every such study ran on the Intel Xeon)"
    rec["machine"] = {**rec["machine"], "type": record.machine_type(rec["machine"])}
    if rec["wall_s"] is None:
        filled.append("wall_s")
    rec["filled_in_afterwards"] = filled
    return {k: rec[k] for k in ("command", "python", "commit", "dirty", "date", "wall_s")} | {
        "machine": rec["machine"],
        "filled_in_afterwards": filled,
    }


def backfill(root: Path, write: bool = True) -> list[Path]:
    changed = []
    for f in sorted(root.rglob("*.json")):
        if f.name.startswith(("table", "tables")) and f.parent == root:
            continue  # make tables' own output
        data = json.loads(f.read_text())
        if not isinstance(data, dict) or "record" in data:
            continue
        run_cfg = f.parent / "config.json"
        run_config = json.loads(run_cfg.read_text()) if run_cfg.exists() else None
        if run_config is not None and "config" not in run_config:
            run_config = None
        if run_config is not None and "record" in run_config:  # filled in already: its facts
            made = run_config["record"]
            run_config = {**run_config, "commit": made["commit"], "machine": made["machine"]}
        rec = _reconstruct(f.name, data, run_config)
        moved = (
            "command",
            "commit",
            "date",
            "machine",
            *(("wall_s",) if _own_wall(f.name) else ()),
        )
        body = {k: v for k, v in data.items() if k not in moved}
        changed.append(f)
        if write:
            record.write_text(f, json.dumps({"record": rec, **body}, indent=2) + "\n")
    return changed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(record.ROOT / "results"))
    ap.add_argument("--check", action="store_true", help="list the files only")
    args = ap.parse_args(argv)
    changed = backfill(Path(args.root), write=not args.check)
    for f in changed:
        print(("would fill " if args.check else "filled ") + str(f))
    return 1 if args.check and changed else 0


if __name__ == "__main__":
    sys.exit(main())
