"""A watchdog that kills this process's simulators when it dies, however it dies.

ViZDoom starts each game's engine as a child process. If the process that owns the game is
SIGKILLed (or killed for memory, or crashes), nothing of it runs to close the game: the engines
are reparented to init and live on, ignoring SIGTERM and holding the terminal's pipes. So each
process that starts engines also starts, once, a tiny watchdog that reads a pipe from it. The
kernel closes that pipe when the owner dies, for any reason; the watchdog then SIGKILLs the
engines it was told about. A PID is killed only if its start time is still the one recorded, so
an engine closed normally, whose PID the system gave to another process since, is left alone.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import subprocess
import sys
import threading

_WATCHDOG = r"""
import os, signal, sys
pids = {}
for line in sys.stdin:
    pid, start = line.split()
    pids[int(pid)] = start
for pid, start in pids.items():
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
        if stat[stat.rindex(")") + 2 :].split()[19] == start:
            os.kill(pid, signal.SIGKILL)
    except (OSError, ValueError, IndexError):
        pass
"""

_lock = threading.Lock()
_watchdog: tuple[int, subprocess.Popen] | None = None  # (owner pid, process)


def children(name: str) -> dict[int, str]:
    """This process's direct children called ``name``: PID -> start time (clock ticks)."""
    me, out = os.getpid(), {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        comm = stat[stat.index("(") + 1 : stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2 :].split()
        if comm == name and int(fields[1]) == me:
            out[int(entry)] = fields[19]
    return out


def _pipe() -> subprocess.Popen:
    global _watchdog
    if _watchdog is None or _watchdog[0] != os.getpid():  # none yet, or inherited by a fork
        proc = subprocess.Popen(
            [sys.executable, "-c", _WATCHDOG],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # a Ctrl-C at the terminal is the trainer's to handle
            text=True,
        )
        _watchdog = (os.getpid(), proc)
        atexit.register(_release, proc)
    return _watchdog[1]


def _release(proc: subprocess.Popen) -> None:
    """At a normal exit: close the pipe (the watchdog then kills what is left) and reap it."""
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


@contextlib.contextmanager
def adopting(name: str):
    """Every child process called ``name`` started inside the block is killed when this
    process dies. Blocks are serialised, so that each sees only its own children appear."""
    with _lock:
        before = children(name)
        yield
        new = {p: s for p, s in children(name).items() if p not in before}
        if new:
            pipe = _pipe().stdin
            pipe.write("".join(f"{p} {s}\n" for p, s in new.items()))
            pipe.flush()
