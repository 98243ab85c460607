"""``make bench-peers``: our trainer beside Sample Factory and Stable-Baselines3, on dtc and hgs.

Five peers, each a whole command from a fresh process:

- ``ours_vrbfn``, ``ours_cnn``: ``python -m experiments.train --method vrbfn|cnn`` with the
  method's defaults (Table 1's settings);
- ``sb3_cnn_policy``, ``sb3_our_cnn``: SB3's PPO with ``CnnPolicy``, and with the paper's CNN as
  its features extractor and our ``cnn`` method's PPO settings (``experiments.bench.sb3_peer``),
  on 8 ``SubprocVecEnv`` copies of our env;
- ``sample_factory``: Sample Factory 2.1.1's APPO with its own Doom model, in its own venv
  (``experiments/bench/sf_peer.py``; what differs from our task is in its ``DIFFERENCES``).

Two parts for each (peer, task), each its own invocation with its own record, written to
``results/peers/<task>/<peer>-<part>.json`` and skipped once there (``--redo`` runs it again):

- ``throughput``: agent steps per second over ``--steps`` (200,000) training steps, the whole
  command's wall time (imports, compilation, env start-up, training; no evaluation);
- ``wall``: training for the same wall time (``--minutes``, 30), each peer's step count its
  throughput times that time (our trainer anneals over ``--steps``, so a run cannot just be cut),
  then ``--episodes`` (100) greedy test episodes. A peer's speed over a long run is not its
  speed over the throughput command (start-up weighs less; hgs's episodes grow longer as it
  learns, so fewer resets), so a training whose wall misses the minutes by more than
  ``--tolerance`` (20 %) is planned once more, from its own steps over its own wall, and trained
  again from scratch; the part keeps the first plan's figures beside the second's. Its run
  directory is ``runs/bench_peers/<task>/<peer>/`` (the second plan's, ``<peer>-replanned/``).
  A wall cannot span a resume, so a training stopped half way starts over (its directory
  removed) instead of resuming from its checkpoints; a finished one keeps its figures in
  ``trained.json`` before the test episodes run, so a failed test repeats only the test, and
  ``--redo`` removes both directories and trains again.

After each part the parts are merged into ``results/bench_peers.json``: every figure, and ratios
to ours (Sample Factory against ``ours_vrbfn`` and ``ours_cnn``, SB3 against ``ours_cnn``) where
both parts were made on the same machine type. Timings need the cores to themselves: the share
of CPU time busy just before each part is in its figures.

    python -m experiments.bench.peers [--tasks dtc hgs] [--peers ...] [--parts throughput wall]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

from vrbfn_jax import record

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "results"
SF_PYTHON = ROOT / ".venv-sf" / "bin" / "python"
TASKS = ("dtc", "hgs")
PARTS = ("throughput", "wall")
TOLERANCE = 0.2  # how far a wall part's training may miss its minutes, as a share


class Peer(NamedTuple):
    label: str
    against: tuple[str, ...]  # which of ours its ratios use


PEERS = {
    "ours_vrbfn": Peer("ours, VRBFN (experiments.train --method vrbfn)", ()),
    "ours_cnn": Peer("ours, the paper's CNN (experiments.train --method cnn)", ()),
    "sb3_cnn_policy": Peer("SB3 PPO, CnnPolicy (NatureCNN)", ("ours_cnn",)),
    "sb3_our_cnn": Peer("SB3 PPO, the paper's CNN and our cnn settings", ("ours_cnn",)),
    "sample_factory": Peer("Sample Factory 2.1.1 APPO, its Doom model", ("ours_vrbfn", "ours_cnn")),
}


class PeerError(RuntimeError):
    """A peer's command failed, or a part it needs is missing: one line."""


def train_command(peer: str, task: str, steps: int, workdir: Path, episodes: int) -> list[str]:
    """The command that trains ``peer`` on ``task`` for ``steps`` agent steps in ``workdir``
    (ours also runs its ``episodes`` test episodes; 0 for none)."""
    py = sys.executable
    if peer.startswith("ours_"):
        return [
            *(py, "-m", "experiments.train", "--env", task, "--method", peer.removeprefix("ours_")),
            *("--steps", str(steps), "--eval-episodes", str(episodes), "--runs", str(workdir)),
        ]
    if peer.startswith("sb3_"):
        policy = peer.removeprefix("sb3_")
        return [
            *(py, "-m", "experiments.bench.sb3_peer", "train", "--task", task),
            *("--policy", policy, "--steps", str(steps), "--out", str(workdir / "model.zip")),
        ]
    script = str(ROOT / "experiments" / "bench" / "sf_peer.py")
    return [str(SF_PYTHON), script, "train", "--task", task, "--steps", str(steps),
            "--train-dir", str(workdir)]  # fmt: skip


def eval_command(peer: str, task: str, episodes: int, workdir: Path) -> list[str]:
    """The test episodes of a peer's trained model (ours: in its training command)."""
    if peer.startswith("sb3_"):
        return [sys.executable, "-m", "experiments.bench.sb3_peer", "eval", "--task", task,
                "--episodes", str(episodes), "--out", str(workdir / "model.zip")]  # fmt: skip
    script = str(ROOT / "experiments" / "bench" / "sf_peer.py")
    return [str(SF_PYTHON), script, "eval", "--task", task, "--episodes", str(episodes),
            "--train-dir", str(workdir)]  # fmt: skip


def _run(cmd: list[str], log: Path) -> tuple[float, dict]:
    """Runs ``cmd`` (its output to ``log``); its wall time and the JSON of its last stdout line
    (``{}`` if none)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {shlex.join(cmd)}\n")
        f.flush()
        proc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=f, text=True)
        f.write(proc.stdout)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise PeerError(f"`{shlex.join(cmd[:4])} ...` exited {proc.returncode}; see {log}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    return wall, (json.loads(lines[-1]) if lines else {})


def _ours_steps(steps: int, num_envs: int = 8, rollout: int = 128) -> int:
    """The env steps our trainer runs for ``--steps``: whole updates of 8 x 128."""
    return steps // (num_envs * rollout) * num_envs * rollout


def planned_steps(steps_per_s: float, minutes: float) -> int:
    """The steps a peer trains for in ``minutes`` at its measured speed; one of our updates at
    least (8 x 128 steps), the least our trainer runs."""
    return max(int(steps_per_s * minutes * 60), _ours_steps(1024))


def score(returns: list[float] | None = None, summary: dict | None = None) -> dict:
    """Mean, std, n and the normal 95 % interval of the mean, from the episodes' returns or
    from our ``eval.json``'s ``{"episodes", "native_return": {"mean", "std"}}``."""
    if returns is not None:
        n = len(returns)
        mean = sum(returns) / n
        std = math.sqrt(sum((r - mean) ** 2 for r in returns) / n)
    else:
        n = summary["episodes"]
        mean, std = summary["native_return"]["mean"], summary["native_return"]["std"]
    half = 1.96 * std / math.sqrt(n) if n > 1 else float("nan")
    return {"mean": mean, "std": std, "episodes": n, "ci95": [mean - half, mean + half]}


def part_path(results: Path, task: str, peer: str, part: str) -> Path:
    return results / "peers" / task / f"{peer}-{part}.json"


def read_part(results: Path, task: str, peer: str, part: str) -> dict | None:
    path = part_path(results, task, peer, part)
    return json.loads(path.read_text()) if path.exists() else None


def throughput(peer: str, task: str, steps: int, runs: Path) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_peers_") as tmp:
        cmd = train_command(peer, task, steps, Path(tmp), episodes=0)
        wall, out = _run(cmd, runs / "logs" / f"{task}-{peer}.log")
    done = out.get("steps") or _ours_steps(steps)
    return {"steps": done, "command_wall_s": round(wall, 1), "steps_per_s": round(done / wall, 1)}


def _train(peer: str, task: str, steps: int, workdir: Path, episodes: int, log: Path) -> dict:
    """Trains ``peer`` for ``steps`` in ``workdir``: ``{"steps", "train_wall_s"}``, or the
    figures of the training already finished there."""
    # Kept before the test episodes run, so that a failed test repeats only the test and never
    # trains again.
    trained_path = workdir / "trained.json"
    if trained_path.exists():
        return json.loads(trained_path.read_text())
    if workdir.exists():
        # Every trainer here resumes from its checkpoints, and a wall cannot span a resume: it
        # would time the rest of the steps alone. An unfinished training starts over.
        print(f"{task} {peer}: {workdir} holds an unfinished training; starting over", flush=True)
        shutil.rmtree(workdir)
    train_wall, out = _run(train_command(peer, task, steps, workdir, episodes), log)
    if peer.startswith("ours_"):
        train_wall -= _ours_eval(workdir, task, peer)["wall_s"]  # it ran its test too
    trained = {
        "steps": out.get("steps") or _ours_steps(steps),
        "train_wall_s": round(train_wall, 1),
    }
    workdir.mkdir(parents=True, exist_ok=True)
    trained_path.write_text(json.dumps(trained))
    return trained


def off_plan(train_wall_s: float, minutes: float, tolerance: float) -> bool:
    """Whether a training's wall missed ``minutes`` by more than ``tolerance`` (a share)."""
    return abs(train_wall_s / (minutes * 60) - 1) > tolerance


def wall(
    peer: str,
    task: str,
    minutes: float,
    episodes: int,
    results: Path,
    runs: Path,
    tolerance: float = TOLERANCE,
    redo: bool = False,
) -> dict:
    """Trains ``peer`` for ``minutes`` at its measured speed (again, from its own speed, where
    that missed by more than ``tolerance``) and tests it. Trainings finished in ``runs`` by an
    earlier try are kept (only their test repeats) unless ``redo``."""
    tp = read_part(results, task, peer, "throughput")
    if tp is None:
        raise PeerError(f"{task} {peer}: the wall part needs its throughput part first")
    log = runs / "logs" / f"{task}-{peer}-wall.log"
    workdir, replanned = runs / task / peer, runs / task / f"{peer}-replanned"
    if redo:
        for old in (workdir, replanned):
            shutil.rmtree(old, ignore_errors=True)
    trained = _train(peer, task, planned_steps(tp["steps_per_s"], minutes), workdir, episodes, log)
    first = None
    if off_plan(trained["train_wall_s"], minutes, tolerance):
        first = dict(trained)
        if peer.startswith("ours_"):  # ours ran its test episodes too: what the first plan gave
            first["native_return"] = score(summary=_ours_eval(workdir, task, peer))
        own_speed = trained["steps"] / trained["train_wall_s"]
        workdir = replanned
        trained = _train(peer, task, planned_steps(own_speed, minutes), workdir, episodes, log)
    if peer.startswith("ours_"):
        result = score(summary=_ours_eval(workdir, task, peer))
    else:
        _, ev = _run(eval_command(peer, task, episodes, workdir), log)
        result = score(returns=ev["returns"])
    return {
        "steps": trained["steps"],
        "planned_minutes": minutes,
        "tolerance": tolerance,
        "planned_from": "throughput" if first is None else "its first training's speed",
        "first_plan": first,
        "train_wall_s": trained["train_wall_s"],
        "native_return": result,
    }


def _ours_eval(workdir: Path, task: str, peer: str) -> dict:
    """Our training command's ``eval.json`` (its greedy test episodes)."""
    method = peer.removeprefix("ours_")
    return json.loads((workdir / task / method / "seed0" / "eval.json").read_text())


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 3) if b > 0 and a >= 0 else None


def merge(results: Path) -> dict:
    """Every part, and each peer's ratios to ours on the same machine type."""
    tasks: dict = {}
    for task in TASKS:
        for peer in PEERS:
            for part in PARTS:
                got = read_part(results, task, peer, part)
                if got is not None:
                    tasks.setdefault(task, {}).setdefault(peer, {})[part] = got
    ratios: dict = {}
    for task, peers in tasks.items():
        for peer, parts in peers.items():
            for ours in PEERS[peer].against:
                mine = peers.get(ours, {})
                row = {}
                for part in PARTS:
                    a, b = parts.get(part), mine.get(part)
                    if a is None or b is None:
                        continue
                    if a["record"]["machine"]["type"] != b["record"]["machine"]["type"]:
                        row[part] = "n/a: other machine types"
                    elif part == "throughput":
                        row["steps_per_s"] = _ratio(a["steps_per_s"], b["steps_per_s"])
                    else:
                        sa, sb = a["native_return"]["mean"], b["native_return"]["mean"]
                        row["score"] = _ratio(sa, sb)
                        row["score_difference"] = round(sa - sb, 3)
                if row:
                    ratios.setdefault(task, {})[f"{peer}/{ours}"] = row
    return {
        "peers": {k: p.label for k, p in PEERS.items()},
        "tasks": tasks,
        "ratios": ratios,
        "sample_factory_differences": _sf_differences(),
    }


def _sf_differences() -> dict:
    from experiments.bench import sf_peer

    return sf_peer.DIFFERENCES


def cpu_busy(seconds: float = 2.0, stat: Path = Path("/proc/stat")) -> float | None:
    """The share of the machine's CPU time spent busy over the next ``seconds``, from
    ``/proc/stat`` (``None`` where there is none). Unlike the load average, it does not carry
    the last part's load into the next."""

    def sample():
        fields = [int(v) for v in stat.read_text().split("\n", 1)[0].split()[1:]]
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
        return sum(fields), idle

    try:
        total0, idle0 = sample()
        time.sleep(seconds)
        total1, idle1 = sample()
    except (OSError, ValueError, IndexError):
        return None
    spent = total1 - total0
    return round(1 - (idle1 - idle0) / spent, 3) if spent > 0 else None


def cpu_probe(n: int = 2_000_000, repeats: int = 3) -> float:
    """Seconds a fixed one-core workload takes now, the best of ``repeats``. One machine is not
    always as fast (a shared host can slow it with no busy share of its own to show), so each
    part times this at its start and end, beside :func:`cpu_busy`."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        sum(i * i for i in range(n))
        best = min(best, time.perf_counter() - t0)
    return round(best, 4)


def run_part(peer: str, task: str, part: str, args) -> Path:
    cmd = ["python", "-m", "experiments.bench.peers", "--tasks", task, "--peers", peer,
           "--parts", part, "--steps", str(args.steps), "--minutes", str(args.minutes),
           "--tolerance", str(args.tolerance), "--episodes", str(args.episodes)]  # fmt: skip
    stamp = dataclasses.replace(record.begin(), python=shlex.join(cmd))
    busy, probe = cpu_busy(), cpu_probe()
    if part == "throughput":
        figures = throughput(peer, task, args.steps, args.runs)
    else:
        figures = wall(peer, task, args.minutes, args.episodes, args.results, args.runs,
                       args.tolerance, redo=args.redo)  # fmt: skip
    figures = {
        "peer": peer,
        "task": task,
        "part": part,
        "cpu_busy_at_start": busy,
        "cpu_probe_s": {"start": probe, "end": cpu_probe()},
        **figures,
    }
    path = part_path(args.results, task, peer, part)
    path.parent.mkdir(parents=True, exist_ok=True)
    return record.write_json(path, figures, stamp)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--peers", nargs="+", default=list(PEERS))
    ap.add_argument("--parts", nargs="+", default=list(PARTS))
    ap.add_argument("--steps", type=int, default=200_000, help="throughput: training steps")
    ap.add_argument("--minutes", type=float, default=30.0, help="wall: training minutes")
    ap.add_argument("--tolerance", type=float, default=TOLERANCE,
                    help="wall: plan again if training misses --minutes by this share")  # fmt: skip
    ap.add_argument("--episodes", type=int, default=100, help="wall: test episodes")
    ap.add_argument("--redo", action="store_true", help="run parts already written again")
    ap.add_argument("--results", type=Path, default=RESULTS, help="where the parts go")
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "bench_peers",
                    help="the wall parts' run directories and every command's log")  # fmt: skip
    args = ap.parse_args(argv)
    args.results, args.runs = args.results.resolve(), args.runs.resolve()
    for name, given, allowed in (("task", args.tasks, TASKS), ("peer", args.peers, PEERS),
                                 ("part", args.parts, PARTS)):  # fmt: skip
        bad = [g for g in given if g not in allowed]
        if bad:
            ap.error(f"unknown {name} {bad[0]!r}; allowed: {', '.join(allowed)}")
    if min(args.steps, args.minutes, args.episodes, args.tolerance) <= 0:
        ap.error("--steps, --minutes, --episodes and --tolerance must be > 0")
    if "sample_factory" in args.peers and not SF_PYTHON.exists():
        ap.error(f"Sample Factory's venv {SF_PYTHON.parent.parent} is missing: make bench-peers")
    record.invoked("experiments.bench.peers", sys.argv[1:] if argv is None else argv)
    for part in PARTS:  # every throughput first: the wall parts take their step counts from it
        if part not in args.parts:
            continue
        for task in args.tasks:
            for peer in args.peers:
                if read_part(args.results, task, peer, part) is not None and not args.redo:
                    print(f"{task} {peer} {part}: done before, skipped", flush=True)
                    continue
                if (busy := cpu_busy(1.0)) is not None and busy > 0.2:
                    print(f"warning: the CPUs are {busy:.0%} busy: a timing wants them idle")
                try:
                    path = run_part(peer, task, part, args)
                except PeerError as err:
                    print(f"error: {err}", file=sys.stderr)
                    return 1
                print(f"{task} {peer} {part}: {path}", flush=True)
                write_merged(args.results)  # after each part: a stopped bench keeps what it did
    write_merged(args.results)
    return 0


def write_merged(results: Path) -> None:
    """``bench_peers.json``: :func:`merge` of every part under ``results``, if there is one."""
    if any((results / "peers").glob("*/*.json")):
        record.write_json(results / "bench_peers.json", merge(results), record.begin())


if __name__ == "__main__":
    sys.exit(main())
