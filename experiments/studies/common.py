"""What every study command shares: it locates a trained run with ``experiments.train``'s flags,
takes its own after ``--``, and writes ``study_<name>.json`` into the run directory with its record
(``vrbfn_jax.record``)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from experiments.train import guard, parse, split_debug
from vrbfn_jax import config as C
from vrbfn_jax import evaluate as E
from vrbfn_jax import kept, record, rundir


def acted_with(path: Path) -> dict:
    """Which run a study acts with (``run``), from which file (``agent``), and, for an agent
    trained again after the cell's was lost (``experiments.tools.retrain``), how it was made and
    whether it repeats the cell (``retrained``)."""
    shown = path.relative_to(record.ROOT) if path.is_relative_to(record.ROOT) else path
    out = {"run": str(shown), "agent": kept.FILE if (path / kept.FILE).exists() else "checkpoints"}
    if made := rundir.read_json(path / rundir.RETRAINED_RECORD):
        out["retrained"] = {
            "placed": made["placed"],
            "repeats_the_cell": made["verdict"]["same"],
            "cell": made["cell"],
            "machine_type": made["machine_type"],
            "cell_machine_type": made["cell_machine_type"],
            "command": made["record"]["command"],
            "commit": made["record"]["commit"],
        }
    return out


def main(
    argv: list[str] | None,
    name: str,
    doc: str,
    flags: Callable[[argparse.ArgumentParser], None],
    study: Callable[[C.TrainConfig, argparse.Namespace, Callable], dict],
) -> int:
    """``study(cfg, own_flags, log) -> record`` for the run that ``argv`` names, holding its
    lock. Exit status 0; 2 with one line for a bad flag, a missing or unfinished run (a
    ConfigError) or a run in use; 1 with one line for a file that cannot be read or written."""
    argv, debug = split_debug(sys.argv[1:] if argv is None else argv)
    record.invoked(f"experiments.studies.{name}", argv)
    i = argv.index("--") if "--" in argv else len(argv)
    own = argparse.ArgumentParser(prog=f"study_{name} ... --", add_help=False, exit_on_error=False)
    flags(own)

    def body() -> int:
        cfg = parse(argv[:i], description=doc)
        try:
            args = own.parse_args(argv[i + 1 :])
        except (argparse.ArgumentError, SystemExit) as err:
            raise C.ConfigError(f"after --: {err}") from None
        # The code that runs, taken before a study of many minutes, not after it.
        stamp = record.begin()
        log = lambda m: print(m, flush=True)  # noqa: E731
        with E.hold_trained(cfg, log):
            result = study(cfg, args, log)
            path = rundir.run_path(cfg)
            body = {"study": name, **acted_with(path), **result}
            out = record.write_json(path / f"study_{name}.json", body, stamp)
        print(f"wrote {out}")
        return 0

    return guard(body, debug)
