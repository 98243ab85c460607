"""How a result was made: the command, the code, the date, the time it took and the machine.

Every JSON result (a run's ``config.json`` and ``eval*.json``, a study, a benchmark, the random
policy's scores, auto's pretraining cache) carries one ``"record"`` entry, and :func:`write_json`
is the one function that writes it:

- ``command``: the command line as typed (``make exp ENV=hgs SEED=0``, from the Makefile's
  ``VRBFN_COMMAND``; a sweep cell: the sweep's command), and ``python``: the
  ``python -m experiments.<name> ...`` that repeats this result alone;
- ``commit`` and ``dirty``: the checkout's HEAD, and whether tracked code (or an untracked file
  git does not ignore) differed from it; ``results/`` is not code and never counts;
- ``date``: when the command started (UTC), ``wall_s``: how long it had run at the write;
- ``machine``: the CPU model, the instruction-set flags XLA's CPU kernels depend on, cores, OS
  and the versions that decide the numbers.

**A machine type** is the CPU model plus those flags (:func:`machine_type`): XLA compiles for
the flags it finds, so two CPUs of one model name but other flags (AVX-512 or not, AMX or not)
round differently, and the same seed is bit-identical only within one type.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# The packages whose versions change the numbers (or the frames).
VERSIONED = (
    *("jax", "jaxlib", "flax", "optax", "numpy", "vizdoom", "pybullet", "orbax-checkpoint"),
    "gymnax",  # experiments/jax_native.py's environments
)
COMMAND_ENV = "VRBFN_COMMAND"  # set by the Makefile to the make command line as typed


def isa_flags(cpuinfo: str | None = None) -> list[str]:
    """The CPU's instruction-set flags that XLA's CPU code generation uses: ``fma``, the ``avx``
    family (``avx``, ``avx2``, ``avx512*``, ``avx_vnni``) and ``amx*``, sorted."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return []
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags = line.split(":", 1)[1].split()
            return sorted({f for f in flags if f == "fma" or f.startswith(("avx", "amx"))})
    return []


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name (this project's machines differ: Intel or AMD, and flags)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    for line in cpuinfo.splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def machine_type(m: dict) -> str:
    """A machine record's type, as a short readable name: ``<cpu model> [<id>]``, the id a hash
    of the model and the flag set, so that equal ids repeat each other bit for bit. A record
    without flags (made before they were recorded) has type ``<cpu model> [flags unknown]``."""
    cpu = m.get("cpu", "unknown")
    if "isa" not in m:
        return f"{cpu} [flags unknown]"
    marks = [f for f in ("avx2", "avx512f", "amx_tile") if f in m["isa"]]
    return f"{cpu} ({', '.join(marks) or 'no avx2'}) [{type_id(m)}]"


def type_id(m: dict) -> str:
    """The id in a machine record's type (it must have flags): a hash of the model and the flag
    set, so that equal ids repeat each other bit for bit."""
    return hashlib.sha1(
        json.dumps([m.get("cpu", "unknown"), sorted(m["isa"])]).encode()
    ).hexdigest()[:8]


def _versions() -> dict:
    out = {}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def machine() -> dict:
    """What a result was made on: CPU model and flags, cores, OS, versions and jax's devices."""
    import jax

    info = {
        "cpu": cpu_model(),
        "isa": isa_flags(),
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": _versions(),
        "jax_backend": jax.default_backend(),
        "jax_devices": [str(d) for d in jax.devices()],
    }
    info["type"] = machine_type(info)
    return info


def _git(*args: str, root: Path | None = None) -> str:
    return subprocess.run(
        ["git", *args], capture_output=True, text=True, check=True, cwd=root or ROOT
    ).stdout.strip()


def code_version(root: Path | None = None) -> tuple[str, bool | None]:
    """``(commit, dirty)`` of the checkout at ``root`` (default: the one this package runs
    from); ``("unknown", None)`` outside a git checkout."""
    try:
        commit = _git("rev-parse", "HEAD", root=root)
        status = _git("status", "--porcelain", "--", ".", ":!results", root=root)
    except (OSError, subprocess.CalledProcessError):
        return "unknown", None
    return commit, bool(status)


@dataclasses.dataclass(frozen=True)
class Invocation:
    """How this process was asked for its result: the command as typed, and the ``python -m``
    command that repeats it alone."""

    command: str
    python: str
    extra: tuple[tuple[str, str], ...] = ()


_invocation: Invocation | None = None


def python_command(module: str, argv: list[str]) -> str:
    return shlex.join(["python", "-m", module, *argv])


def invoked(module: str, argv: list[str], command: str | None = None, **extra: str) -> None:
    """Says how this process was invoked (the entry points call it first): ``module`` and
    ``argv`` give the ``python -m`` command; ``command`` the line as typed (default: the
    Makefile's ``VRBFN_COMMAND`` if make started us, else the ``python -m`` command)."""
    global _invocation
    py = python_command(module, argv)
    typed = command or (os.environ.get(COMMAND_ENV) if os.environ.get("MAKELEVEL") else None)
    _invocation = Invocation(typed or py, py, tuple(sorted(extra.items())))


def invocation() -> Invocation:
    """What :func:`invoked` said, else this process's own command line (``python -m <module>``
    for a module run as a program)."""
    if _invocation is not None:
        return _invocation
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if spec is not None and spec.name:
        module = spec.name.removesuffix(".__main__")
        invoked(module, sys.argv[1:])
        return _invocation
    argv = [os.path.basename(sys.argv[0]) if sys.argv else "python", *sys.argv[1:]]
    text = shlex.join(["python", *argv])
    typed = os.environ.get(COMMAND_ENV) if os.environ.get("MAKELEVEL") else None
    return Invocation(typed or text, text)


@dataclasses.dataclass(frozen=True)
class Stamp:
    """A record begun when the work began: :func:`begin`, then :func:`write_json` at the end."""

    command: str
    python: str
    commit: str
    dirty: bool | None
    date: str
    t0: float
    extra: tuple[tuple[str, str], ...] = ()

    def finish(self) -> dict:
        return {
            "command": self.command,
            "python": self.python,
            **dict(self.extra),
            "commit": self.commit,
            "dirty": self.dirty,
            "date": self.date,
            "wall_s": round(time.perf_counter() - self.t0, 2),
            "machine": machine(),
        }


def begin(root: Path | None = None) -> Stamp:
    """The record of work that starts now: this process's invocation and the code it runs
    (taken now, not minutes later when the result is written). ``root``: the checkout whose
    commit it names, for a script that runs from a checkout beside an installed wheel."""
    inv = invocation()
    commit, dirty = code_version(root)
    date = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    return Stamp(inv.command, inv.python, commit, dirty, date, time.perf_counter(), inv.extra)


def write_text(path: Path, text: str | bytes) -> None:
    """Writes a file (text, or bytes) whole or not at all (a temporary beside it, then a
    rename): a crash or a full disk never leaves a truncated file in its place."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb" if isinstance(text, bytes) else "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: Path, body: dict, stamp: Stamp) -> Path:
    """Writes ``{"record": <stamp, finished now>, **body}`` to ``path``, atomically."""
    if "record" in body:
        raise ValueError("a result's body must not carry a 'record' of its own")
    path = Path(path)
    write_text(path, json.dumps({"record": stamp.finish(), **body}, indent=2) + "\n")
    return path
