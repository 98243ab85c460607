"""A run directory, ``<runs>/<env>/<method>/seed<k>/``: config, metrics, TensorBoard, checkpoints.

Checkpoints are Orbax ``CheckpointManager`` steps (absolute path, the last 3 kept), each holding
the training state, the fixed extractor params and the RNG key as one pytree, and the loop's
counters as JSON beside it.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import errno
import io
import json
import logging
import math
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path

import jax
import numpy as np

from vrbfn_jax import __version__, extract, ppo, record
from vrbfn_jax import config as C
from vrbfn_jax.extras import needed

with needed("train", __name__):
    import orbax.checkpoint as ocp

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


# ``<results>/retrained/<type>/<env>/<method>/seed<k>/``: a committed cell whose agent was not
# kept, trained again on another machine type for its studies (``experiments.tools.retrain``).
# Another run than the cell's: only studies read it, one level below where cells are found.
RETRAINED = "retrained"
RETRAINED_RECORD = "retrained.json"  # in a run trained again: how, and whether it repeats the cell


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


FIELDS_FILE = "fields.npz"


def write_fields(path: Path, snapshots: dict[int, extract.RBFParams]) -> None:
    """``fields.npz``: the receptive fields after each update of ``snapshots`` (0: as drawn),
    as ``update`` int32[S] and the :class:`~vrbfn_jax.extract.RBFParams` arrays stacked,
    float32[S, N, ...]."""
    ups = sorted(snapshots)
    arrays = {
        name: np.stack([np.asarray(getattr(snapshots[u], name), np.float32) for u in ups])
        for name in extract.RBFParams._fields
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, update=np.asarray(ups, np.int32), **arrays)
    record.write_text(path / FIELDS_FILE, buf.getvalue())


def read_fields(path: Path) -> dict[int, extract.RBFParams]:
    """``fields.npz`` as written by :func:`write_fields` (``{}`` if there is none)."""
    f = path / FIELDS_FILE
    if not f.exists():
        return {}
    try:
        with np.load(f) as z:
            names = extract.RBFParams._fields
            return {
                int(u): extract.RBFParams(*(z[n][i] for n in names))
                for i, u in enumerate(z["update"])
            }
    except (OSError, ValueError, KeyError) as err:
        raise unreadable(f, _first_line(err)) from None


class RunIOError(RuntimeError):
    """A run's file that cannot be read or written: one line that names it, says why, and what
    to do."""


def unreadable(f: Path, why: str) -> RunIOError:
    return RunIOError(
        f"{f} is unreadable ({why}); restore it, or pass --overwrite to start the run afresh"
    )


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return text[0][:200] if text else type(err).__name__


def _no_space(err: BaseException) -> bool:
    """A full disk, as the OS says it (ENOSPC, EDQUOT) or as Orbax's TensorStore does."""
    if isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    return "No space left on device" in str(err) or "os_error_code='28'" in str(err)


def io_failure(err: BaseException, doing: str, path: Path | str | None = None) -> RunIOError:
    """``err`` (an OSError, or a library's error about a file) as one line."""
    where = path or getattr(err, "filename", None) or "?"
    if _no_space(err):
        return RunIOError(
            f"no space left on the device while {doing} {where}; free some space and run the "
            "same command again: it resumes from the last good checkpoint"
        )
    code = getattr(err, "errno", None)
    cause = getattr(err, "strerror", None) or _first_line(err)
    if code in (errno.EACCES, errno.EPERM, errno.EROFS):
        advice = "make it writable, or choose another --runs (RUNS=...)"
    elif code in (errno.ENOENT, errno.ENOTDIR):
        advice = "a folder on the way is missing or is a file: check --runs (RUNS=...)"
    else:
        advice = "run the same command again once that is fixed"
    return RunIOError(f"{doing} {where} failed ({cause}); {advice}")


def _read_json(f: Path) -> dict:
    try:
        data = json.loads(f.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise unreadable(f, f"not JSON: {_first_line(err)}") from None
    except OSError as err:
        raise unreadable(f, err.strerror or _first_line(err)) from None
    if not isinstance(data, dict):
        raise unreadable(f, "not a JSON object")
    return data


def read_record(path: Path) -> dict:
    """The whole of ``path``'s config.json (config, version, record, resumes)."""
    data = _read_json(path / "config.json")
    if not isinstance(data.get("config"), dict):
        raise unreadable(path / "config.json", "it holds no 'config'")
    return data


def read_config(path: Path) -> dict | None:
    """The saved config of ``path``'s run, or None if there is none; an unreadable or truncated
    config.json is a :class:`RunIOError`."""
    return read_record(path)["config"] if (path / "config.json").exists() else None


def compare(path: Path, current: dict) -> list[str] | None:
    """How the config saved in ``path`` differs from ``current`` (dotted field names, see
    ``config.differences``); None where nothing is saved. Unreadable: :class:`RunIOError`."""
    saved = read_config(path)
    return None if saved is None else C.differences(saved, current)


def read_json(f: Path) -> dict | None:
    """A result file (eval.json, ...), or None if absent; unreadable: :class:`RunIOError`."""
    return _read_json(f) if f.exists() else None


def _summary_writer(logdir: Path, purge_step: int):
    """tensorboardX's writer, imported without torch. tensorboardX imports torch whenever it is
    installed (the dev extra has it), only to recognise torch tensors, which a run never logs;
    that import is 2 to 5 s of every run's start. So, unless torch is loaded already, it is
    marked absent for the moment of the import (tensorboardX then uses numpy alone)."""
    if "tensorboardX" not in sys.modules and "torch" not in sys.modules:
        sys.modules["torch"] = None  # type: ignore[assignment]  # `import torch` fails
        try:
            import tensorboardX  # noqa: F401
        finally:
            del sys.modules["torch"]
    from tensorboardX import SummaryWriter

    return SummaryWriter(str(logdir), purge_step=purge_step)


class MetricsLog:
    """metrics.csv (one row per update) and TensorBoard scalars, resumable at an update."""

    def __init__(self, path: Path, resume_update: int):
        self.csv_path = path / "metrics.csv"
        rows = read_metrics(path) if resume_update and self.csv_path.exists() else []
        # Rows written after the checkpoint we resume from are dropped: they will be redone.
        # The file is rewritten whole or not at all, then appended to.
        rows = [r for r in rows if int(r["update"]) <= resume_update]
        text = io.StringIO()
        out = csv.DictWriter(text, fieldnames=CSV_FIELDS)
        out.writeheader()
        out.writerows({k: r.get(k, "") for k in CSV_FIELDS} for r in rows)
        try:
            record.write_text(self.csv_path, text.getvalue())
            self._file = self.csv_path.open("a", newline="")
        except OSError as err:
            raise io_failure(err, "writing", self.csv_path) from err
        self._csv = csv.DictWriter(self._file, fieldnames=CSV_FIELDS)
        self._tb = _summary_writer(path / "tb", resume_update + 1)

    def write(self, row: dict) -> None:
        clean = {k: row.get(k, "") for k in CSV_FIELDS}
        try:
            write_row(self._csv, self._file, clean)
        except OSError as err:
            doing = f"writing update {row['update']}'s row to"
            raise io_failure(err, doing, self.csv_path) from err
        step = int(row["env_steps"])
        for k, v in clean.items():
            if k not in ("update", "env_steps") and isinstance(v, float | int) and math.isfinite(v):
                self._tb.add_scalar(f"train/{k}", v, step)

    def close(self) -> None:
        self._file.close()
        self._tb.close()


def write_row(writer: csv.DictWriter, file, row: dict) -> None:
    """One metrics row, flushed to the file (the tests replace it to fill the disk)."""
    writer.writerow(row)
    file.flush()


def read_metrics(path: Path) -> list[dict]:
    """metrics.csv's rows. A last line cut short by a crash (no newline, or missing fields) is
    left out, so a resumed run redoes it; an unreadable file is a :class:`RunIOError`."""
    f = path / "metrics.csv"
    try:
        text = f.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise unreadable(f, getattr(err, "strerror", None) or _first_line(err)) from None
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]  # cut short by a crash
    reader = csv.DictReader(lines)
    if lines and (reader.fieldnames is None or "update" not in reader.fieldnames):
        raise unreadable(f, "no header with an 'update' column")
    rows = []
    for i, r in enumerate(reader, start=2):
        if None in r or any(v is None for v in r.values()) or not r["update"].isdigit():
            if i == len(lines):
                break  # the last line, cut short
            raise unreadable(f, f"line {i} is not a metrics row")
        rows.append(r)
    return rows


@contextlib.contextmanager
def held_stderr():
    """Holds back what this process writes to its stderr (file descriptor 2, so C++ libraries'
    logs too) inside the block; yields a function that returns it so far. On an exception the
    held text is written out only if a traceback was asked for (``VRBFN_DEBUG=1``): the error
    itself, as one line, is what the user sees."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as held:

        def text() -> str:
            held.flush()
            held.seek(0)
            return held.read().decode(errors="replace")

        os.dup2(held.fileno(), 2)
        try:
            yield text
        except BaseException:
            if debug_asked():
                os.write(saved, text().encode())
            raise
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


DEBUG_ENV = "VRBFN_DEBUG"  # set (not "" or "0"): failures show their tracebacks too


def debug_asked() -> bool:
    """Whether ``VRBFN_DEBUG`` asks for tracebacks (the CLI's ``--debug`` sets it)."""
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


class _ReportedWriteFailures(logging.Filter):
    """Drops Orbax's log of a write thread's exception (absl, ERROR, with its traceback). The
    thread hands that exception to its save, which raises it, and the caller reports it in one
    line. When another write of the same save fails first, the save raises before this thread
    ends, so its log would come after that line, at whatever level the logger has by then."""

    def filter(self, record: logging.LogRecord) -> bool:
        return debug_asked() or "_SignalingThread.run() raised" not in str(record.msg)


logging.getLogger("absl").addFilter(_ReportedWriteFailures())


def _orbax_threads() -> list[threading.Thread]:
    """Orbax's live write threads (its futures' ``_SignalingThread``), where this Orbax has them."""
    from orbax.checkpoint._src.futures import future

    kind = getattr(future, "_SignalingThread", None)
    if not isinstance(kind, type):
        return []
    return [t for t in threading.enumerate() if isinstance(t, kind) and t.is_alive()]


@contextlib.contextmanager
def _quiet_failures():
    """Orbax's and TensorStore's threads print each failure of a write (absl's log, and the
    tracebacks of callbacks on the aborted event loop) before the save raises it."""
    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.CRITICAL)
    try:
        with held_stderr():
            yield
    finally:
        absl.setLevel(level)


# How long a failed save's writes still in flight get to finish before their event loop closes.
DRAIN_S = 30.0


def _run_sync_drained(coro):
    """Orbax's ``asyncio_utils._run_sync_via_new_loop`` (each synchronous save's coroutine on an
    event loop of its own, closed after it), but the loop closes only once every task on it has
    finished. When one write of a save fails (a full disk), the save's coroutine raises while
    its other TensorStore writes are still in flight; their completion callbacks, from
    TensorStore's threads, then post to a loop that Orbax has closed, and each prints a
    traceback (``RuntimeError: Event loop is closed``) after the save's error has been
    reported. Waiting for them (each ends at once: it writes or fails) ends those callbacks on
    the open loop. A task still pending after ``DRAIN_S`` is cancelled, and the exceptions of
    the tasks that failed beside the save's own are taken as read."""
    loop = asyncio.new_event_loop()
    created: list[asyncio.Task] = []

    def task_factory(loop, coro, **kwargs):
        task = asyncio.Task(coro, loop=loop, **kwargs)
        created.append(task)
        return task

    loop.set_task_factory(task_factory)
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(coro)
    finally:
        pending = asyncio.all_tasks(loop)
        if pending:
            _, late = loop.run_until_complete(asyncio.wait(pending, timeout=DRAIN_S))
            for task in late:
                task.cancel()
            if late:
                loop.run_until_complete(asyncio.gather(*late, return_exceptions=True))
        # The save reports its failure once, as its own error. Its other writes that failed
        # too, finished before or during the drain, hold exceptions nobody awaited; asyncio
        # would log each ("Task exception was never retrieved") when it is collected.
        for task in created:
            if task.done() and not task.cancelled():
                task.exception()
        asyncio.set_event_loop(None)
        loop.close()


def _drain_failed_saves() -> None:
    """Installs :func:`_run_sync_drained` in Orbax, where this Orbax has the function it
    replaces (0.12: ``asyncio_utils._run_sync_via_new_loop``, which ``run_sync`` calls)."""
    from orbax.checkpoint._src import asyncio_utils

    if callable(getattr(asyncio_utils, "_run_sync_via_new_loop", None)):
        asyncio_utils._run_sync_via_new_loop = _run_sync_drained


_drain_failed_saves()


class CheckpointError(RuntimeError):
    """No checkpoint of a run can be read."""


def _fit(raw, like):
    """``raw`` (nested dicts and lists, by name and index) in the structure and dtypes of
    ``like``: each of ``like``'s leaves is looked up along its own path."""

    def find(path, leaf):
        node = raw
        for k in path:
            node = node[getattr(k, "name", getattr(k, "key", getattr(k, "idx", None)))]
        return np.asarray(node, dtype=leaf.dtype).reshape(leaf.shape)

    return jax.tree_util.tree_map_with_path(find, like)


class Checkpoints:
    """Orbax checkpoints of a pytree (the trainer's ``{"state", "fixed", "key"}``) plus JSON
    counters, by update. A typed PRNG ``key`` entry is stored as its raw data."""

    def __init__(self, path: Path, keep: int | None = 3):
        self.dir = (path / "checkpoints").resolve()  # Orbax refuses relative paths
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False)
        self._mgr = ocp.CheckpointManager(self.dir, options=options)

    def latest(self) -> int | None:
        return self._mgr.latest_step()

    def steps(self) -> list[int]:
        """The updates whose checkpoints are on disk, in order."""
        return sorted(self._mgr.all_steps())

    def save(self, update: int, tree, meta: dict) -> None:
        """Saves the checkpoint of ``update`` whole, or raises :class:`RunIOError` in one line
        with nothing of it left behind: the checkpoints before it stay as they were."""
        if "key" in tree:
            tree = {**tree, "key": jax.random.key_data(tree["key"])}
        try:
            with _quiet_failures():
                self._mgr.save(
                    update,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(tree), meta=ocp.args.JsonSave(meta)
                    ),
                )
                self._mgr.wait_until_finished()
        except Exception as err:  # noqa: BLE001 - Orbax raises many kinds for a failed write
            self._discard_partial()
            if isinstance(err, OSError) or _no_space(err):
                doing = f"saving the checkpoint of update {update} in"
                raise io_failure(err, doing, self.dir) from err
            raise

    def _discard_partial(self) -> None:
        """Removes what a failed save left: Orbax's temporary folders, once its threads that
        may still write into them have stopped (``close`` does not wait for the write threads of
        a save that raised before they ended)."""
        with _quiet_failures(), contextlib.suppress(Exception):
            self._mgr.close()
            for thread in _orbax_threads():
                thread.join(DRAIN_S)
        for tmp in self.dir.glob("*.orbax-checkpoint-tmp*"):
            shutil.rmtree(tmp, ignore_errors=True)

    def restore(self, update: int, like, upgrade=None) -> tuple[dict, dict]:
        """The tree of ``update`` in the structure of ``like``, and its counters. ``upgrade``, if
        given, maps a checkpoint of an older layout (read as nested dicts and lists) to the
        names of ``like``'s; it is tried only when the checkpoint does not fit ``like``."""
        if "key" in like:
            like = {**like, "key": jax.random.key_data(like["key"])}
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        try:
            out = self._mgr.restore(
                update,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()
                ),
            )
        except Exception:  # noqa: BLE001 - Orbax raises many kinds for a tree of another shape
            if upgrade is None:
                raise
            out = self._mgr.restore(
                update,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()
                ),
            )
            out = {"state": _fit(upgrade(out["state"]), like), "meta": out["meta"]}
        tree = dict(out["state"])
        if "key" in tree:
            tree["key"] = jax.random.wrap_key_data(np.asarray(tree["key"]))
        return tree, dict(out["meta"])

    def restore_latest(self, like, log=print, upgrade=None) -> tuple[int, dict, dict] | None:
        """``(update, tree, meta)`` of the newest readable checkpoint, or None if there is none.

        An unreadable one (a crash mid-write, a damaged disk) is named in a warning and the one
        before it is tried; if none can be read, :class:`CheckpointError` says so in one line.
        """
        steps = sorted(self._mgr.all_steps(), reverse=True)
        for update in steps:
            try:
                tree, meta = self.restore(update, like, upgrade)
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
