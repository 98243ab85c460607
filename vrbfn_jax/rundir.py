"""A run directory, ``<runs>/<env>/<method>/seed<k>/``: config, metrics, TensorBoard, checkpoints.

Checkpoints are Orbax ``CheckpointManager`` steps (absolute path, the last 3 kept), each holding
the training state, the fixed extractor params and the RNG key as one pytree, and the loop's
counters as JSON beside it.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from vrbfn_jax import __version__, ppo, record
from vrbfn_jax import config as C

CSV_FIELDS = (
    "update",
    "env_steps",
    "episodes",
    "return_mean",
    "native_return_mean",
    "length_mean",
    *ppo.METRIC_NAMES,
    "steps_per_s",
    "time_sim_s",
    "time_act_s",
    "time_learn_s",
    "restarts",
)
# Columns that measure the machine, not the computation: they differ between identical runs.
TIMING_FIELDS = ("steps_per_s", "time_sim_s", "time_act_s", "time_learn_s")


def run_path(cfg: C.TrainConfig) -> Path:
    """``<runs>/<env>/<method>[-<label>]/seed<k>/``."""
    method = f"{cfg.method}-{cfg.label}" if cfg.label else cfg.method
    return Path(cfg.runs).resolve() / cfg.env / method / f"seed{cfg.seed}"


def write_config(path: Path, cfg: C.TrainConfig, stamp: record.Stamp) -> None:
    """config.json: the resolved config and the record of the command that started the run.
    A resumed run keeps what its file holds and adds the resuming command's record to
    ``resumes``."""
    path.mkdir(parents=True, exist_ok=True)
    f = path / "config.json"
    body = {"config": C.to_dict(cfg), "version": __version__}
    if not f.exists():
        record.write_json(f, body, stamp)
        return
    saved = read_record(path)
    saved["resumes"] = [*saved.get("resumes", []), stamp.finish()]
    record.write_text(f, json.dumps({**saved, **body}, indent=2) + "\n")


def read_record(path: Path) -> dict:
    """The whole of ``path``'s config.json (config, version, record, resumes)."""
    return json.loads((path / "config.json").read_text())


def read_config(path: Path) -> dict | None:
    f = path / "config.json"
    return json.loads(f.read_text())["config"] if f.exists() else None


class MetricsLog:
    """metrics.csv (one row per update) and TensorBoard scalars, resumable at an update."""

    def __init__(self, path: Path, resume_update: int):
        from tensorboardX import SummaryWriter

        self.csv_path = path / "metrics.csv"
        rows = []
        if resume_update and self.csv_path.exists():
            with self.csv_path.open() as f:
                rows = [r for r in csv.DictReader(f) if int(r["update"]) <= resume_update]
        # Rows written after the checkpoint we resume from are dropped: they will be redone.
        self._file = self.csv_path.open("w", newline="")
        self._csv = csv.DictWriter(self._file, fieldnames=CSV_FIELDS)
        self._csv.writeheader()
        self._csv.writerows(rows)
        self._file.flush()
        self._tb = SummaryWriter(str(path / "tb"), purge_step=resume_update + 1)

    def write(self, row: dict) -> None:
        clean = {k: row.get(k, "") for k in CSV_FIELDS}
        self._csv.writerow(clean)
        self._file.flush()
        step = int(row["env_steps"])
        for k, v in clean.items():
            if k not in ("update", "env_steps") and isinstance(v, float | int) and math.isfinite(v):
                self._tb.add_scalar(f"train/{k}", v, step)

    def close(self) -> None:
        self._file.close()
        self._tb.close()


def read_metrics(path: Path) -> list[dict]:
    with (path / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


class CheckpointError(RuntimeError):
    """No checkpoint of a run can be read."""


class Checkpoints:
    """Orbax checkpoints of a pytree (the trainer's ``{"state", "fixed", "key"}``) plus JSON
    counters, by update. A typed PRNG ``key`` entry is stored as its raw data."""

    def __init__(self, path: Path, keep: int | None = 3):
        self.dir = (path / "checkpoints").resolve()  # Orbax refuses relative paths
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False)
        self._mgr = ocp.CheckpointManager(self.dir, options=options)

    def latest(self) -> int | None:
        return self._mgr.latest_step()

    def save(self, update: int, tree, meta: dict) -> None:
        if "key" in tree:
            tree = {**tree, "key": jax.random.key_data(tree["key"])}
        self._mgr.save(
            update,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)
            ),
        )
        self._mgr.wait_until_finished()

    def restore(self, update: int, like) -> tuple[dict, dict]:
        if "key" in like:
            like = {**like, "key": jax.random.key_data(like["key"])}
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        out = self._mgr.restore(
            update,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
            ),
        )
        tree = dict(out["state"])
        if "key" in tree:
            tree["key"] = jax.random.wrap_key_data(np.asarray(tree["key"]))
        return tree, dict(out["meta"])

    def restore_latest(self, like, log=print) -> tuple[int, dict, dict] | None:
        """``(update, tree, meta)`` of the newest readable checkpoint, or None if there is none.

        An unreadable one (a crash mid-write, a damaged disk) is named in a warning and the one
        before it is tried; if none can be read, :class:`CheckpointError` says so in one line.
        """
        steps = sorted(self._mgr.all_steps(), reverse=True)
        for update in steps:
            try:
                tree, meta = self.restore(update, like)
            except Exception as err:  # noqa: BLE001 - Orbax raises many kinds for bad data
                reason = str(err).strip().splitlines()[0][:160] if str(err).strip() else ""
                log(
                    f"warning: the checkpoint at update {update} ({self.dir / str(update)}) "
                    f"cannot be read ({type(err).__name__}: {reason}); trying an older one"
                )
                continue
            return update, tree, meta
        if steps:
            raise CheckpointError(
                f"none of the checkpoints in {self.dir} (updates {', '.join(map(str, steps))}) "
                "can be read; remove that folder to start the run afresh"
            )
        return None

    def close(self) -> None:
        self._mgr.close()
