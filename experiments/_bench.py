"""Timing helpers shared by the benchmarks, and the record written beside each result."""

from __future__ import annotations

import datetime
import json
import platform
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import jax

from vrbfn_jax import rundir

RESULTS = Path(__file__).resolve().parent.parent / "results"


def time_call(fn: Callable[[], object], *, reps: int = 10, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in seconds, with JAX results blocked on."""
    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def time_interleaved(
    fns: dict[str, Callable[[], object]], *, reps: int = 10, warmup: int = 2
) -> dict[str, float]:
    """Median wall time of each ``fn()``, the calls interleaved so that load from other
    processes on this shared machine falls on all of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            jax.block_until_ready(fn())
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - t0)
    return {k: sorted(v)[len(v) // 2] for k, v in times.items()}


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).parent,
        )
        # Code only: a benchmark rewrites results/ itself, which must not mark the next dirty.
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!results"],
            capture_output=True,
            text=True,
            cwd=RESULTS.parent,
        ).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# The commit whose code runs, taken when the benchmark starts (it imports this module), not when
# it writes its result minutes later.
_COMMIT_AT_START = git_commit()


def machine() -> dict:
    return {
        **rundir.machine(),
        "processor": platform.processor() or platform.machine(),
        "jax_devices": [str(d) for d in jax.devices()],
    }


def write_result(name: str, figures: dict, command: str, wall_s: float) -> Path:
    """Writes ``results/<name>.json`` with the figures and how they were obtained."""
    RESULTS.mkdir(exist_ok=True)
    record = {
        "command": command,
        "commit": _COMMIT_AT_START,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "wall_s": round(wall_s, 2),
        "machine": machine(),
    }
    if clash := set(record) & set(figures):  # a figure must not hide how it was obtained
        raise ValueError(f"figures use the record's own keys: {sorted(clash)}")
    record |= figures
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path
