"""One writer per run directory: a lock file that names its holder.

A command that trains, evaluates or studies a run directory holds ``<run>/.lock`` for its
lifetime. The file is made whole beside the lock and hard-linked into place: ``link`` fails if
the lock exists, atomically, on local disks and on NFS alike (``fcntl`` locks are not honoured by
every network file system). It holds the holder's host, process id and start time, the date and
the command, so that a refusal can say who holds it.

- Held by a live process: refused (:class:`RunLocked`, one line, exit status 2).
- Held by a dead process on this host (a SIGKILL, the OOM killer, a reboot): taken over, with a
  warning.
- Held from another host: never taken over by itself (a paused process is not a dead one), only
  with ``--break-lock``, which the refusal names.

A process may take the same lock again (a sweep cell holds its run directory across training and
the sampled evaluation): the lock is released when the outermost holder lets go.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from vrbfn_jax import record
from vrbfn_jax.config import ConfigError

NAME = ".lock"
BREAK_FLAG = "--break-lock"

_held: dict[Path, int] = {}  # lock file -> how many times this process holds it
_made: dict[Path, list[Path]] = {}  # lock file -> the folders its acquire created, deepest first


class RunLocked(ConfigError):
    """The directory is another command's: one line that names the holder and what to do."""


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/<pid>/stat`` after the command name (state first)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _proc_start(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (tells a reused pid apart)."""
    stat = _proc_stat(pid)
    return stat[19] if stat else None


def _boot_id() -> str | None:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def me() -> dict:
    pid = os.getpid()
    return {
        "host": socket.gethostname(),
        "pid": pid,
        "start": _proc_start(pid),
        "boot": _boot_id(),
        "since": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": record.invocation().command,
    }


def alive(holder: dict) -> bool:
    """Whether a holder on this host still runs (its pid, started when it was, since this boot)."""
    if holder.get("boot") and holder["boot"] != _boot_id():
        return False
    pid = int(holder.get("pid", -1))
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    stat = _proc_stat(pid)
    if stat is not None and stat[0] in ("Z", "X"):  # exited, not yet reaped by its parent
        return False
    start = holder.get("start")
    return start is None or stat is None or stat[19] == start


def _read(f: Path) -> dict | None:
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return None


def _place(f: Path, holder: dict) -> bool:
    """Puts ``holder`` at ``f`` if nothing is there; False if something is."""
    tmp = f.with_name(f"{NAME}.{holder['host']}.{holder['pid']}.tmp")
    tmp.write_text(json.dumps(holder) + "\n")
    try:
        os.link(tmp, f)
        return True
    except FileExistsError:
        return False
    except OSError:  # a file system without hard links: exclusive creation instead
        try:
            fd = os.open(f, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as out:
            out.write(json.dumps(holder) + "\n")
        return True
    finally:
        tmp.unlink(missing_ok=True)


def describe(holder: dict | None) -> str:
    if holder is None:
        return "an unreadable lock file"
    return (
        f"pid {holder.get('pid')} on host {holder.get('host')} since {holder.get('since')} "
        f"({holder.get('command', '?')})"
    )


def _take_over(f: Path, stale: dict | None) -> bool:
    """Moves the stale lock ``stale`` aside; False if another process changed it meanwhile."""
    aside = f.with_name(f"{NAME}.stale.{os.getpid()}")
    try:
        os.rename(f, aside)
    except FileNotFoundError:
        return True  # its holder let go meanwhile
    if _read(aside) != stale:  # we moved a fresh lock: put it back and let it win
        with contextlib.suppress(OSError):
            os.link(aside, f)
        aside.unlink(missing_ok=True)
        return False
    aside.unlink(missing_ok=True)
    return True


def acquire(
    path: Path, break_lock: bool = False, log: Callable[[str], None] = print, wait: bool = False
) -> Path:
    """Takes ``path``'s lock (making ``path``), or raises :class:`RunLocked`. ``wait`` waits for
    a live holder instead (a shared cache that one command builds for all)."""
    path = path.resolve()
    f = path / NAME
    if f in _held:
        _held[f] += 1
        return f
    made = [d for d in (path, *path.parents) if not d.exists()]
    path.mkdir(parents=True, exist_ok=True)
    mine, told = me(), False
    while True:
        if _place(f, mine):
            _held[f], _made[f] = 1, made
            return f
        _made.pop(f, None)
        holder = _read(f)
        if holder is None:  # a lock being written, or damaged: look again before judging it
            time.sleep(0.2)
            if not f.exists():
                continue
            if (holder := _read(f)) is None:
                if not break_lock:
                    raise RunLocked(
                        f"{path} has an unreadable lock file {f}; if no command is using this "
                        f"directory, remove that file or pass {BREAK_FLAG}"
                    )
                _take_over(f, None)
                continue
        local = holder is not None and holder.get("host") == mine["host"]
        if holder is not None and (break_lock or (local and not alive(holder))):
            why = "as --break-lock asks" if break_lock else "its process is gone"
            log(f"warning: taking over the lock of {path} from {describe(holder)}: {why}")
            _take_over(f, holder)
            continue
        if wait:
            if not told:
                log(f"waiting for {describe(holder)}, which holds {path} ...")
                told = True
            time.sleep(2.0)
            continue
        raise _refusal(path, holder, local)


def _refusal(path: Path, holder: dict | None, local: bool) -> RunLocked:
    where = (
        "wait for it to finish or stop it"
        if local
        else f"if that process is no longer running, pass {BREAK_FLAG}"
    )
    return RunLocked(f"{path} is in use by {describe(holder)}; {where}")


def check(path: Path, break_lock: bool = False) -> None:
    """Raises :class:`RunLocked` if :func:`acquire` would refuse ``path`` now (a sweep asks
    before it starts a cell); takes nothing."""
    f = path / NAME
    if break_lock or not f.exists() or f.resolve() in _held:
        return
    holder = _read(f)
    local = holder is not None and holder.get("host") == socket.gethostname()
    if holder is None or not local or alive(holder):
        raise _refusal(path, holder, local)


def release(f: Path) -> None:
    if f not in _held:
        return
    _held[f] -= 1
    if _held[f]:
        return
    del _held[f]
    holder = _read(f)
    if holder is not None and (holder.get("host"), holder.get("pid")) == (
        socket.gethostname(),
        os.getpid(),
    ):
        f.unlink(missing_ok=True)
    # A command that wrote nothing (refused, or a bad argument) leaves no empty folder behind.
    for d in _made.pop(f, []):
        try:
            d.rmdir()
        except OSError:
            break


def clear(path: Path) -> None:
    """Empties a directory that this process holds, but for its lock (``--overwrite``)."""
    for child in path.iterdir():
        if child.name == NAME:
            continue
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


@contextlib.contextmanager
def hold(
    path: Path, break_lock: bool = False, log: Callable[[str], None] = print, wait: bool = False
) -> Iterator[Path]:
    """``with hold(run_dir):`` the directory is this process's until the block ends."""
    f = acquire(path, break_lock, log, wait)
    try:
        yield f
    finally:
        release(f)
