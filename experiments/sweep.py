"""``make sweep``: every (env, method, seed) cell as a Ray task, each an ordinary run directory.

    make sweep ENVS="dtc hgs mwh" METHODS=vrbfn SEEDS="0 1 2 3 4"
    python -m experiments.sweep --envs hgs --methods vrbfn cnn --seeds 0 1 [-- --ppo.lr 1e-4]

Flags after ``--`` go to every cell's ``experiments.train``. A cell is trained by the same
``train()`` as ``make exp`` into ``<runs>/<env>/<method>/seed<k>/``, so a cell and a hand-started
run are interchangeable; then, unless ``--no-sampled``, it is evaluated again with sampled
actions (``eval_sample.json``). Re-running a sweep resumes it: finished cells are skipped before
any task starts, broken ones resume from their checkpoints.

Ray decides how many cells run at once from ``--cpus-per-cell``. With no ``--address`` (nor
``RAY_ADDRESS``) a local Ray cluster is started on this machine; otherwise the sweep joins that
cluster, whose nodes must see the same checkout and ``--runs`` folder. A cell whose worker dies
is retried by Ray (``--retries``) and resumes from its checkpoint. Each cell logs to
``train.log`` in its run directory.

Exit status: 0 every cell finished, 1 some cell failed (the others ran), 2 bad arguments,
130 interrupted by Ctrl-C or SIGTERM (running cells checkpointed; run the same command again
to resume).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import socket
import sys
import time
import uuid
import warnings
from pathlib import Path
from typing import NamedTuple

from experiments.train import parse
from vrbfn_jax import config as C
from vrbfn_jax import evaluate as E
from vrbfn_jax import lock, record, rundir


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A grid of runs; everything else is ``experiments.train``'s, after ``--``."""

    envs: tuple[str, ...] = ("hgs",)
    """Tasks: dtc, hgs, mwh, loc, reach."""
    methods: tuple[str, ...] = ("vrbfn",)
    """Methods, as ``make exp``'s METHOD."""
    seeds: tuple[int, ...] = (0,)
    """Seeds (the paper's protocol: 0 1 2 3 4)."""
    steps: int = 1_000_000
    """Env steps per cell (the paper's budget: one million)."""
    eval_episodes: int = 1000
    """Test episodes per cell and policy (paper: 1000)."""
    sampled: bool = True
    """Also evaluate each cell with sampled actions (``eval_sample.json``) beside the greedy one."""
    runs: str = "runs"
    """Root folder of the run directories (shared by every node of a cluster)."""
    cpus_per_cell: float = 2.0
    """CPUs each cell asks Ray for: a node of N CPUs runs N / this cells at once."""
    retries: int = 3
    """Times Ray retries a cell whose worker died (a crash, the OOM killer, a lost node)."""
    address: str | None = None
    """A Ray cluster to join (``ray start --head`` prints it); None: ``RAY_ADDRESS``, else a new
    local cluster on this machine."""


class Cell(NamedTuple):
    """One (env, method, seed) of the grid; ``label``, the train arguments' ``--label``, names
    it as its run directory does (``hgs/cnn-frozen_ppo/seed2``)."""

    env: str
    method: str
    seed: int
    label: str = ""

    def __str__(self) -> str:
        row = f"{self.method}-{self.label}" if self.label else self.method
        return f"{self.env}/{row}/seed{self.seed}"


class CellResult(NamedTuple):
    """What a cell reports: ``status`` is train()'s ("finished", "already_done",
    "interrupted", "nonfinite"), or "failed" with ``error`` (one line)."""

    cell: Cell
    status: str
    path: str
    eval: dict | None = None
    eval_sample: dict | None = None
    wall_s: float = 0.0
    host: str = ""
    error: str = ""
    attempts: int | None = None


def cell_argv(sweep: SweepConfig, cell: Cell, train_args: list[str]) -> list[str]:
    """The ``experiments.train`` arguments of one cell."""
    return [
        *("--env", cell.env, "--method", cell.method, "--seed", str(cell.seed)),
        *("--steps", str(sweep.steps), "--eval-episodes", str(sweep.eval_episodes)),
        *("--runs", str(Path(sweep.runs).resolve()), *train_args),
    ]


def plan(sweep: SweepConfig, train_args: list[str]) -> list[tuple[Cell, C.TrainConfig]]:
    """Every cell's validated config, before anything starts: a bad value anywhere is one
    ConfigError that names the cell."""
    if not (sweep.envs and sweep.methods and sweep.seeds):
        raise C.ConfigError("a sweep needs at least one env, one method and one seed")
    if sweep.cpus_per_cell <= 0 or sweep.retries < 0:
        raise C.ConfigError("cpus_per_cell must be > 0 and retries >= 0")
    out = []
    for env in sweep.envs:
        for method in sweep.methods:
            for seed in dict.fromkeys(sweep.seeds):
                cell = Cell(env, method, seed)
                try:
                    cfg = parse(cell_argv(sweep, cell, train_args))
                except C.ConfigError as err:
                    raise C.ConfigError(f"cell {cell}: {err}") from None
                out.append((cell._replace(label=cfg.label), cfg))
    return out


def _wants_sampled(sweep: SweepConfig, cfg: C.TrainConfig) -> bool:
    return sweep.sampled and cfg.method != "random" and cfg.eval_episodes > 0


def done_before(sweep: SweepConfig, cfg: C.TrainConfig) -> tuple[dict, dict | None] | None:
    """(greedy eval, sampled eval) of a cell that has nothing left to do, else None."""
    from vrbfn_jax import train as T

    ev = T.finished(cfg)
    if ev is None:
        return None
    if not _wants_sampled(sweep, cfg):
        return ev, None
    sample = E.read_eval(rundir.run_path(cfg), "eval_sample.json")
    return None if sample is None else (ev, sample)


def run_cell(
    sweep: SweepConfig, cell: Cell, cfg: C.TrainConfig, argv: list[str], command: str
) -> CellResult:
    """One cell, in a Ray worker: train (or resume), then the sampled evaluation, holding the
    run directory's lock across both. Its records name the sweep's ``command`` and the
    ``python -m experiments.train`` command (``argv``) that repeats the cell alone."""
    from vrbfn_jax import train as T

    record.invoked("experiments.train", argv, command=command, sweep_cell=str(cell))
    t0 = time.perf_counter()
    path = rundir.run_path(cfg)

    def log(msg: str) -> None:
        path.mkdir(parents=True, exist_ok=True)  # --overwrite may have just removed it
        with open(path / "train.log", "a") as f:
            print(msg, file=f)

    host = socket.gethostname()
    try:
        held = lock.acquire(path, cfg.break_lock, log)
    except lock.RunLocked as err:
        return CellResult(cell, "locked", str(path), host=host, error=str(err))
    try:
        log(f"--- sweep cell {cell} on {host}, pid {os.getpid()}, {time.strftime('%F %T')}")
        out = T.train(cfg, log=log, progress=False)
        ev_s = None
        if out.status in ("finished", "already_done") and _wants_sampled(sweep, cfg):
            ev_s = E.read_eval(path, "eval_sample.json")
            if ev_s is None:
                ev_s = E.reevaluate(dataclasses.replace(cfg, eval_policy="sample"), log=log)[1]
    finally:
        lock.release(held)
    wall = time.perf_counter() - t0
    return CellResult(cell, out.status, str(path), out.eval, ev_s, wall, host)


def score(ev: dict | None) -> str:
    """A test summary in a few characters: the native return (and success rate)."""
    if not ev or not ev.get("episodes"):
        return "-"
    n = ev["native_return"]
    text = f"{n['mean']:.3g} +- {n['std']:.3g}"
    if "success_rate" in ev:
        text += f" ({ev['success_rate']:.0%} successes)"
    return text


def _minutes(s: float) -> str:
    return f"{int(s // 60)} min {int(s % 60):02d} s"


def _line(r: CellResult) -> str:
    if r.status == "failed":
        return f"{r.cell}: FAILED: {r.error}"
    if r.status == "locked":
        return f"{r.cell}: LOCKED: {r.error}"
    if r.status in ("finished", "already_done"):
        where = f" on {r.host}" if r.host else ""
        sampled = f", sampled {score(r.eval_sample)}" if r.eval_sample else ""
        return (
            f"{r.cell}: {r.status.replace('_', ' ')}: greedy {score(r.eval)}{sampled}"
            f" ({_minutes(r.wall_s)}{where})"
        )
    return f"{r.cell}: {r.status} ({_minutes(r.wall_s)}): {r.path}"


def _error_line(err: BaseException) -> str:
    cause = getattr(err, "cause", None) or err
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[-1] if text else ''}"[:500]


_dashboard: str | None = None  # this sweep's cluster's dashboard, whose state API counts attempts


def _attempts(names: dict[str, Cell]) -> dict[Cell, int]:
    """How many times Ray started each cell's task (from its state API; {} if unreachable)."""
    try:
        from ray.util.state import list_tasks

        # This sweep's own cluster, not whichever one Ray would find first on this machine.
        where = {"address": f"http://{_dashboard}"} if _dashboard else {}
        seen: dict[Cell, int] = {}
        for name, cell in names.items():
            tasks = list_tasks(
                filters=[("name", "=", name)], raise_on_missing_output=False, **where
            )
            seen[cell] = max((t.attempt_number for t in tasks), default=0) + 1
        return seen
    except Exception:  # noqa: BLE001 - a report, never a reason to fail the sweep
        return {}


def summary(results: list[CellResult], wall_s: float) -> str:
    rows = ["| cell | status | greedy | sampled | wall | attempts | run directory |"]
    rows.append("|---|---|---|---|---|---|---|")
    for r in results:
        status = f"{r.status}: {r.error}" if r.status in ("failed", "locked") else r.status
        rows.append(
            f"| {r.cell} | {status} | {score(r.eval)} | {score(r.eval_sample)} | "
            f"{_minutes(r.wall_s)} | {r.attempts if r.attempts else '-'} | {r.path} |"
        )
    ok = sum(r.status in ("finished", "already_done") for r in results)
    rows.append(f"\n{ok}/{len(results)} cells done in {_minutes(wall_s)}.")
    return "\n".join(rows)


def sweep(sweep_cfg: SweepConfig, train_args: list[str], log=print) -> list[CellResult]:
    """Runs the grid on Ray and returns one result per cell, in the grid's order."""
    import ray
    from tqdm import tqdm

    cells = plan(sweep_cfg, train_args)
    results: dict[Cell, CellResult] = {}
    todo = []
    for cell, cfg in cells:
        try:
            before = done_before(sweep_cfg, cfg)
        except (C.ConfigError, rundir.RunIOError) as err:
            results[cell] = CellResult(cell, "failed", str(rundir.run_path(cfg)), error=str(err))
            continue
        if before is not None:
            results[cell] = CellResult(cell, "already_done", str(rundir.run_path(cfg)), *before)
            continue
        try:
            lock.check(rundir.run_path(cfg), cfg.break_lock)
        except lock.RunLocked as err:
            results[cell] = CellResult(cell, "locked", str(rundir.run_path(cfg)), error=str(err))
            continue
        todo.append((cell, cfg))
    for r in results.values():
        log(_line(r))

    t0 = time.perf_counter()
    names: dict[str, Cell] = {}
    if todo:
        if not ray.is_initialized():
            start_ray(sweep_cfg.address or os.environ.get("RAY_ADDRESS") or None)
        task = ray.remote(run_cell)
        command = record.invocation().command
        sweep_id = uuid.uuid4().hex[:8]
        pending = {}
        for cell, cfg in todo:
            name = f"sweep-{sweep_id} {cell}"
            names[name] = cell
            ref = task.options(
                name=name,
                num_cpus=sweep_cfg.cpus_per_cell,
                max_retries=sweep_cfg.retries,
                retry_exceptions=False,
            ).remote(sweep_cfg, cell, cfg, cell_argv(sweep_cfg, cell, train_args), command)
            pending[ref] = (cell, cfg)
        log(
            f"sweep {sweep_id}: {len(todo)} cells to run ({len(cells) - len(todo)} done or "
            f"failed before), {sweep_cfg.cpus_per_cell:g} CPUs each, on Ray "
            f"({ray.cluster_resources().get('CPU', 0):g} CPUs)"
        )
        bar = tqdm(total=len(todo), desc="sweep", unit="cell", disable=not sys.stderr.isatty())
        with _sigterm_as_ctrl_c():
            try:
                _collect(pending, results, bar, log)
            except KeyboardInterrupt:
                log(
                    f"interrupted: asking the {len(pending)} unfinished cells to checkpoint and "
                    "stop (Ctrl-C again to stop at once)"
                )
                for ref in pending:
                    ray.cancel(ref)
                try:
                    _collect(pending, results, bar, log)
                except KeyboardInterrupt:
                    for ref in pending:
                        ray.cancel(ref, force=True)
                    for cell, cfg in pending.values():
                        results[cell] = CellResult(cell, "interrupted", str(rundir.run_path(cfg)))
            finally:
                bar.close()
    attempts = _attempts(names)
    ordered = [results[cell]._replace(attempts=attempts.get(cell)) for cell, _ in cells]
    retried = sum(max(0, (a or 1) - 1) for a in attempts.values())
    log(summary(ordered, time.perf_counter() - t0))
    if names:
        log(
            f"Ray retried {retried} cell attempt(s) after worker deaths."
            if attempts
            else "Ray's state API was not reachable: retries not counted."
        )
    return ordered


ROOT = Path(__file__).resolve().parents[1]
TOKEN_HELP = (
    "give the sweep the cluster's token as every node has it: RAY_AUTH_MODE=token "
    "RAY_AUTH_TOKEN=<token> (`ray get-auth-token` on the head prints it; README, Many runs)"
)


class ClusterError(RuntimeError):
    """The Ray cluster to join cannot be used: one line that says why and what to do."""


def _reachable(address: str) -> None:
    """A TCP connection to the head's port, in seconds (Ray itself retries for minutes)."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise ClusterError(f"RAY_ADDRESS / --address {address!r} is not HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as err:
        raise ClusterError(
            f"no Ray cluster answers at {address} ({err.strerror or err}); start its head "
            "with `ray start --head --port=PORT` (README, Many runs), or unset RAY_ADDRESS to "
            "run the sweep on a cluster of its own on this machine"
        ) from None


def _where() -> str:
    """Runs on a node: imports the project there, as every cell will."""
    import experiments.sweep  # noqa: F401
    import vrbfn_jax  # noqa: F401

    return socket.gethostname()


def start_ray(address: str | None, setup_hook: str | None = None) -> None:
    """Starts a local Ray cluster, or joins the one at ``address``: its head answers, takes
    this driver's token, and every node imports the project from this checkout's path. Each
    way it can fail is a :class:`ClusterError`, one line (Ray's own retry logs held back).

    ``setup_hook``: a ``"module.function"`` that every worker process calls as it starts
    (Ray's ``worker_process_setup_hook``), to instrument the cells (the tests' faults)."""
    import ray

    # Workers import experiments.* from this checkout (it is not an installed package): on a
    # cluster, every node must hold the checkout at this same path.
    env = {"env_vars": {"PYTHONPATH": str(ROOT)}}
    if setup_hook:
        env["worker_process_setup_hook"] = setup_hook
    local = {} if address else {"object_store_memory": 2**28}  # results are small
    if address and address not in ("auto", "local"):
        _reachable(address)
    with warnings.catch_warnings(), rundir.held_stderr() as held:
        # JAX warns at any fork; Ray's fork is followed by exec (its own processes).
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)
        try:
            # "local": a cluster of this sweep's own even when `ray start` left one on this machine
            # (ray.init() would join that one, by its address file in /tmp/ray).
            context = ray.init(
                address=address or "local", log_to_driver=True, runtime_env=env, **local
            )
        except (ray.exceptions.AuthenticationError, ConnectionError) as err:
            if isinstance(err, ConnectionError) and not any(
                word in held() for word in ("InvalidAuthToken", "Unauthenticated")
            ):
                raise ClusterError(f"could not join the Ray cluster at {address} ({err})") from None
            gave = os.environ.get("RAY_AUTH_MODE") == "token" and (
                os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH")
            )
            why = "refused this driver's token" if gave else "asks for a token, and none was given"
            raise ClusterError(f"the Ray cluster at {address} {why}; {TOKEN_HELP}") from None
        except Exception as err:  # noqa: BLE001 - Ray's own startup failures are bare Exceptions
            if type(err) is not Exception:
                raise
            where = f"join the Ray cluster at {address}" if address else "start its Ray cluster"
            raise ClusterError(
                f"the sweep could not {where} ({_error_line(err)}); a loaded machine can make "
                "Ray's start time out: run the same command again (finished cells are skipped)"
            ) from None
    global _dashboard
    _dashboard = getattr(context, "dashboard_url", None) or None
    if address:
        _check_nodes(address)


def _check_nodes(address: str) -> None:
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probe = ray.remote(num_cpus=0, max_retries=0)(_where)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    refs = [
        probe.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
        ).remote()
        for n in nodes
    ]
    try:
        ray.get(refs, timeout=300)
    except Exception as err:  # noqa: BLE001 - a failed import arrives as many kinds of error
        ray.shutdown()
        raise ClusterError(
            f"a node of the Ray cluster at {address} cannot run this project from {ROOT} "
            f"({_error_line(err)}); every node needs this checkout at this same path, with "
            "`make install` done"
        ) from None


def _collect(pending: dict, results: dict, bar, log) -> None:
    import ray
    from ray.exceptions import TaskCancelledError

    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            cell, cfg = pending.pop(ref)
            try:
                r = ray.get(ref)
            except TaskCancelledError:
                r = CellResult(cell, "interrupted", str(rundir.run_path(cfg)))
            except Exception as err:  # noqa: BLE001 - the cell's own error, reported
                r = CellResult(cell, "failed", str(rundir.run_path(cfg)), error=_error_line(err))
            results[cell] = r
            bar.update(1)
            (bar.write if not bar.disable else log)(_line(r))


@contextlib.contextmanager
def _sigterm_as_ctrl_c():
    """SIGTERM (``kill``, a batch scheduler's preemption) takes Ctrl-C's path while the cells run:
    they checkpoint and stop. Set after ``ray.init``, which installs a SIGTERM handler of its own
    that exits the driver at once (and Ray then kills the cells it owned)."""
    try:
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _split_argv(argv: list[str]) -> tuple[list[str], list[str]]:
    if "--" in argv:
        i = argv.index("--")
        return argv[:i], argv[i + 1 :]
    return argv, []


def parse_sweep(argv: list[str]) -> tuple[SweepConfig, list[str]]:
    from experiments.train import cli

    own, train_args = _split_argv(argv)
    return cli(SweepConfig, own, __doc__), train_args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    record.invoked("experiments.sweep", argv)
    try:
        cfg, train_args = parse_sweep(argv)
        plan(cfg, train_args)  # every cell checked before Ray starts
    except C.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        results = sweep(cfg, train_args, log=lambda m: print(m, flush=True))
    except ClusterError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    if any(r.status == "interrupted" for r in results):
        return 130
    return 0 if all(r.status in ("finished", "already_done") for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
