"""Timing helpers shared by the benchmarks, and how each writes its result with its record."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import jax

from vrbfn_jax import record

RESULTS = Path(__file__).resolve().parents[2] / "results"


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


# The record of the benchmark that runs, begun when it starts (it imports this module), not when
# it writes its result minutes later.
_STAMP = record.begin()


def write_result(name: str, figures: dict, command: str) -> Path:
    """Writes ``results/<name>.json``: the figures and their record, ``command`` being the
    ``python -m`` command, every option spelled out, that repeats them."""
    RESULTS.mkdir(exist_ok=True)
    stamp = dataclasses.replace(_STAMP, python=command)
    return record.write_json(RESULTS / f"{name}.json", figures, stamp)
