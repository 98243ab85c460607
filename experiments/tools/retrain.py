"""A committed cell's agent where it was not kept: the cell trained again, for its studies.

    python -m experiments.tools.retrain --env dtc --method cnn --seed 0 [--label L] \\
        [--results results] [--scratch runs/retrain]

The cell is ``<results>/<env>/<method>[-<label>]/seed<k>/``. A cell that keeps its agent file
needs nothing (exit 0). Otherwise it is trained again from its own ``config.json`` into
``<scratch>/`` (a stop resumes from its checkpoints), and the new run's ``metrics.csv`` and
test episodes are compared with the cell's (``compare_runs``: every column but the timings):

- the same (on the machine type that trained the cell, the same seed repeats it bit for bit):
  the new agent file goes into the cell, and ``retrained.json`` says how it was made and that
  it repeats the cell. Every study of the cell then acts with it;
- not the same (another machine type, or a run that no longer repeats): the new run is another
  run. It is copied, without its checkpoints, to
  ``<results>/retrained/<type>/<env>/<method>[-<label>]/seed<k>/`` (``<type>``: this machine's
  short type), with ``retrained.json`` saying why. No table of scores reads it; a resize or
  noise study of it stands in for the cell's in Table 3 and the noise summary, marked (run it
  with ``--runs <results>/retrained/<type>``).

Exit status: 0 done (or nothing to do), 1 a file that cannot be read or written, 2 no such cell,
a bad flag, or a random-action cell (it has no agent).
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
from pathlib import Path

from experiments.tools import compare_runs
from experiments.train import cli, guard, split_debug
from vrbfn_jax import config as C
from vrbfn_jax import kept, pretrain, record, rundir

# What a committed cell holds (never its checkpoints nor its TensorBoard logs).
KEPT_FILES = (
    "config.json",
    "metrics.csv",
    "eval.json",
    "eval_sample.json",
    "curve.png",
    "train.log",
    "fields.npz",
    kept.FILE,
)
# What a committed pretraining cache holds (auto's; its frames and checkpoints stay behind).
CACHE_FILES = ("config.json", "losses.json", "loss.png", "reconstructions.png", pretrain.KEPT)


def cell_path(results: Path, env: str, method: str, seed: int, label: str = "") -> Path:
    """``<results>/<env>/<method>[-<label>]/seed<k>/``."""
    return Path(results) / env / (f"{method}-{label}" if label else method) / f"seed{seed}"


def stand_in_path(results: Path, cell: Path, type_id: str) -> Path:
    """Where the run trained again in ``cell``'s place on the machine type ``type_id``
    (``record.type_id``) lives: under ``<results>/retrained/<type_id>/``."""
    rel = cell.resolve().relative_to(Path(results).resolve())
    return Path(results) / rundir.RETRAINED / type_id / rel


def cell_config(cell: Path) -> C.TrainConfig:
    """The cell's own config (its ``config.json``), validated; a ConfigError if there is none
    or it has no agent to train."""
    saved = rundir.read_config(cell)
    if saved is None:
        raise C.ConfigError(f"no cell in {cell} (no config.json); name a committed run directory")
    cfg = C.validate(C.from_dict(saved))
    if cfg.method == "random":
        raise C.ConfigError(f"{cell} is a random-action cell: it has no agent to train again")
    return cfg


def _copy_cache(cfg: C.TrainConfig, scratch: Path, root: Path) -> None:
    """auto's pretraining cache, what of it an agent needs to act, from ``scratch`` to the same
    place under ``root`` (files already there are kept: a committed cache is not rewritten)."""
    if cfg.method != "auto":
        return
    src = pretrain.cache_path(cfg)
    dst = Path(root) / src.relative_to(Path(scratch).resolve())
    dst.mkdir(parents=True, exist_ok=True)
    for name in CACHE_FILES:
        if (src / name).exists() and not (dst / name).exists():
            shutil.copy2(src / name, dst / name)


def retrain(cell: Path, results: Path, scratch: Path, log=print) -> Path:
    """Trains ``cell`` again into ``scratch`` and places its agent (module doc); returns the run
    directory that now holds an agent for the cell's studies."""
    from vrbfn_jax.train import train

    if (cell / kept.FILE).exists():
        log(f"{cell} keeps its agent ({kept.FILE}): nothing to train")
        return cell
    cfg = dataclasses.replace(cell_config(cell), runs=str(scratch))
    stamp = record.begin()
    outcome = train(cfg, log=log)
    if outcome.status not in ("finished", "already_done"):
        raise C.ConfigError(f"training again stopped ({outcome.status}); run the command again")
    new = rundir.run_path(cfg)
    verdict = compare_runs.compare(cell, new)
    machine = record.machine()
    here = machine["type"]
    theirs = rundir.read_record(cell).get("record", {}).get("machine", {}).get("type")
    body = {
        "retrained": str(new),
        "cell": str(cell),
        "machine_type": here,
        "cell_machine_type": theirs,
        "ignored_columns": list(compare_runs.IGNORED),
        "verdict": verdict,
    }
    if verdict["same"]:
        shutil.copy2(new / kept.FILE, cell / kept.FILE)
        _copy_cache(cfg, scratch, results)
        record.write_json(
            cell / rundir.RETRAINED_RECORD, {**body, "placed": "the cell's own agent"}, stamp
        )
        log(f"the run repeats {cell} bit for bit: its agent is now the cell's ({kept.FILE})")
        return cell
    dest = stand_in_path(results, cell, record.type_id(machine))
    dest.mkdir(parents=True, exist_ok=True)
    for name in KEPT_FILES:
        if (new / name).exists():
            shutil.copy2(new / name, dest / name)
    _copy_cache(cfg, scratch, dest.parents[2])
    why = verdict.get("first_differences") or verdict.get("why") or "its test episodes differ"
    record.write_json(
        dest / rundir.RETRAINED_RECORD, {**body, "placed": "another run, beside the cell"}, stamp
    )
    log(
        f"another run than {cell} (machine type {here}, the cell's {theirs}; {why}): kept in "
        f"{dest}; study it with --runs {dest.parents[2]}"
    )
    return dest


@dataclasses.dataclass(frozen=True)
class RetrainConfig:
    """Which committed cell to train again, and where."""

    env: str
    """The cell's task: dtc, hgs, mwh, loc, reach."""
    method: str
    """The cell's method, as ``make exp``'s METHOD."""
    seed: int
    """The cell's seed."""
    label: str = ""
    """The cell's variant label, if it has one (``<method>-<label>/``)."""
    results: Path = Path("results")
    """The root that holds the cell."""
    scratch: Path = Path("runs") / "retrain"
    """Where the run trains (with its checkpoints; never committed)."""


def main(argv: list[str] | None = None) -> int:
    argv, debug = split_debug(sys.argv[1:] if argv is None else argv)
    record.invoked("experiments.tools.retrain", argv)

    def body() -> int:
        args = cli(RetrainConfig, argv, __doc__)
        cell = cell_path(args.results, args.env, args.method, args.seed, args.label)
        retrain(cell, args.results, args.scratch, log=lambda m: print(m, flush=True))
        return 0

    return guard(body, debug)


if __name__ == "__main__":
    sys.exit(main())
