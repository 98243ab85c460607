"""What every study command shares: it locates a trained run with ``experiments.train``'s flags,
takes its own after ``--``, and writes ``study_<name>.json`` into the run directory with the
command, commit and date."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from collections.abc import Callable

from experiments.train import parse
from vrbfn_jax import config as C
from vrbfn_jax import rundir


def main(
    argv: list[str] | None,
    name: str,
    doc: str,
    flags: Callable[[argparse.ArgumentParser], None],
    study: Callable[[C.TrainConfig, argparse.Namespace, Callable], dict],
) -> int:
    """``study(cfg, own_flags, log) -> record`` for the run that ``argv`` names. Exit status 0,
    or 2 with one line for a bad flag, a missing or unfinished run (a ConfigError)."""
    argv = sys.argv[1:] if argv is None else argv
    i = argv.index("--") if "--" in argv else len(argv)
    own = argparse.ArgumentParser(prog=f"study_{name} ... --", add_help=False, exit_on_error=False)
    flags(own)
    try:
        cfg = parse(argv[:i], description=doc)
        try:
            args = own.parse_args(argv[i + 1 :])
        except (argparse.ArgumentError, SystemExit) as err:
            raise C.ConfigError(f"after --: {err}") from None
        # The commit whose code runs: taken before a study of many minutes, not after it.
        commit = rundir._git_commit()
        record = study(cfg, args, lambda m: print(m, flush=True))
    except C.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    record = {
        "command": " ".join([f"python -m experiments.study_{name}", *argv]),
        "commit": commit,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": rundir.machine(),
        "study": name,
        **record,
    }
    out = rundir.run_path(cfg) / f"study_{name}.json"
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")
    return 0
