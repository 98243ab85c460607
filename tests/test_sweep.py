"""``make sweep`` on a real local Ray cluster, and the tables that aggregate its run directories.

Each sweep here is tiny (cells of 6 updates, 3 test episodes per policy), but the cluster, the
worker processes, Ray's retries and the Ctrl-C path are the real ones.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
import warnings
from pathlib import Path

import pytest

from experiments import aggregate
from experiments import sweep as S
from experiments.reports import tables
from tests.conftest import fixture_run
from vrbfn_jax import config as C
from vrbfn_jax import record, rundir
from vrbfn_jax.record import begin

ray = pytest.importorskip("ray")  # in the project's dependencies: this never skips under make

# Every Ray cluster of the suite starts in one xdist worker, one after another: a head started
# by `ray start` is where a plain ray.init() elsewhere on the machine would go.
pytestmark = pytest.mark.xdist_group("ray")

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--num-envs", "2", "--num-workers", "0", "--rollout-steps", "32", "--checkpoint-every", "2"]


def _sweep(tmp_path, seeds, steps=384, **kw) -> S.SweepConfig:
    return S.SweepConfig(
        envs=("hgs",),
        methods=("vrbfn",),
        seeds=tuple(seeds),
        steps=steps,
        eval_episodes=3,
        runs=str(tmp_path / "runs"),
        cpus_per_cell=1.0,
        **kw,
    )


@pytest.fixture
def fresh_ray():
    """Each test's sweep starts its own local cluster (its workers inherit this env)."""
    yield
    ray.shutdown()


@pytest.mark.slow
def test_a_sweep_runs_reports_a_bad_cell_and_skips_what_is_done(tmp_path, fresh_ray):
    cfg = _sweep(tmp_path, [0, 1, 2, 3])
    # Seed 2's directory holds a run of another config: that cell fails, the others run.
    (_, other), *_ = [(c, t) for c, t in S.plan(cfg, TINY) if c.seed == 2]
    rundir.write_config(rundir.run_path(other), dataclasses.replace(other, steps=64), begin())
    # Seed 3's is held by a command on another host: reported as locked, not retried.
    (_, held), *_ = [(c, t) for c, t in S.plan(cfg, TINY) if c.seed == 3]
    held_dir = rundir.run_path(held)
    held_dir.mkdir(parents=True)
    (held_dir / ".lock").write_text(json.dumps({"host": "node-b", "pid": 7, "since": "then"}))
    logs = []
    results = S.sweep(cfg, TINY, log=logs.append)
    status = {r.cell.seed: r.status for r in results}
    assert status == {0: "finished", 1: "finished", 2: "failed", 3: "locked"}
    assert "different config" in results[2].error and "steps" in results[2].error
    assert (
        "in use by pid 7 on host node-b" in results[3].error and "--break-lock" in results[3].error
    )
    assert results[3].attempts is None and sorted(os.listdir(held_dir)) == [".lock"]
    assert any("| hgs/vrbfn/seed3 | locked: " in m for m in logs)
    sweep_command = record.invocation().command
    for r in results[:2]:
        path = Path(r.path)
        assert r.eval["episodes"] == 3 and r.eval["policy"] == "greedy"
        assert r.eval_sample["policy"] == "sample"
        assert (path / "eval_sample.json").exists() and (path / "curve.png").exists()
        assert "sweep cell hgs/vrbfn/seed" in (path / "train.log").read_text()
        assert r.attempts == 1
        # Each record names the sweep's command and the command that repeats the cell alone.
        for name in ("config.json", "eval.json", "eval_sample.json"):
            made = json.loads((path / name).read_text())["record"]
            assert made["command"] == sweep_command and made["sweep_cell"] == str(r.cell)
            argv = S.cell_argv(cfg, r.cell, TINY)
            assert made["python"] == record.python_command("experiments.train", argv)
        assert not (path / ".lock").exists()
    assert any("hgs/vrbfn/seed0: finished: greedy" in m for m in logs)
    assert any("2/4 cells done" in m for m in logs)
    assert (tmp_path / "runs/hgs/vrbfn/seed2/config.json").exists()  # nothing was lost

    # The same sweep again: the finished cells are skipped before any task starts.
    again = []
    results2 = S.sweep(cfg, TINY, log=again.append)
    assert [r.status for r in results2] == ["already_done", "already_done", "failed", "locked"]
    assert not any("cells to run" in m for m in again)
    assert results2[0].eval == results[0].eval


@pytest.mark.slow
def test_a_cell_whose_worker_dies_is_retried_from_its_checkpoint(tmp_path, monkeypatch, fresh_ray):
    # SIGKILL of the worker after update 2, just after its checkpoint; the retry resumes there.
    monkeypatch.setenv("VRBFN_FAULT", "kill@2")
    hooked = functools.partial(S.start_ray, setup_hook="tests.faults.install")
    monkeypatch.setattr(S, "start_ray", hooked)
    (r,) = S.sweep(_sweep(tmp_path, [0], sampled=False), TINY, log=lambda m: None)
    assert r.status == "finished", r
    assert r.attempts == 2
    log = (Path(r.path) / "train.log").read_text()
    assert log.count("--- sweep cell") == 2
    assert "resuming from the checkpoint at update 2" in log
    rows = rundir.read_metrics(Path(r.path))
    assert [int(x["update"]) for x in rows] == [1, 2, 3, 4, 5, 6]


def _launch(args, log: Path) -> subprocess.Popen:
    """The sweep as a terminal's foreground job: its own process group, Ctrl-C not ignored."""

    def child():
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        os.setpgrp()

    with log.open("w") as out, warnings.catch_warnings():
        warnings.filterwarnings("ignore", "os.fork", RuntimeWarning)  # fork, then exec
        return subprocess.Popen(
            [sys.executable, "-m", "experiments.sweep", *args],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            preexec_fn=child,
        )


@pytest.mark.slow
@pytest.mark.parametrize("stop", ["ctrl-c", "sigterm"])
def test_an_interrupt_checkpoints_the_running_cells_and_the_same_command_resumes(tmp_path, stop):
    """Ctrl-C reaches the terminal's whole process group; SIGTERM (a scheduler's preemption,
    ``kill``) reaches the driver alone. Both take the same path, so the resume that follows is
    checked once."""
    runs = tmp_path / "runs"
    fast = ["--num-envs", "2", "--num-workers", "0", "--rollout-steps", "8"]
    args = [
        *("--envs", "hgs", "--methods", "vrbfn", "--seeds", "0", "--no-sampled"),
        *("--steps", "1600", "--eval-episodes", "3", "--runs", str(runs), "--cpus-per-cell", "1"),
        *("--", *fast, "--checkpoint-every", "40"),
    ]
    path = runs / "hgs/vrbfn/seed0"
    proc = _launch(args, tmp_path / "first.txt")
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (path / "metrics.csv").exists() and len((path / "metrics.csv").read_text().split()) > 3:
            break
        time.sleep(0.2)
    assert proc.poll() is None, (tmp_path / "first.txt").read_text()
    # Freeze the cell so that it cannot finish before the signal reaches it, then send it.
    cell_pid = int(re.search(r"pid (\d+)", (path / "train.log").read_text()).group(1))
    os.kill(cell_pid, signal.SIGSTOP)
    if stop == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal sends
    else:
        os.kill(proc.pid, signal.SIGTERM)
    time.sleep(2)
    os.kill(cell_pid, signal.SIGCONT)
    assert proc.wait(timeout=180) == 130, (tmp_path / "first.txt").read_text()
    first = (tmp_path / "first.txt").read_text()
    assert "interrupted: asking the 1 unfinished cells to checkpoint" in first
    assert "hgs/vrbfn/seed0: interrupted" in first
    saved = rundir.Checkpoints(path)
    at = saved.latest()
    saved.close()
    assert at is not None and 2 < at < 100, at
    if stop == "sigterm":
        return

    proc = _launch(args, tmp_path / "second.txt")
    assert proc.wait(timeout=300) == 0, (tmp_path / "second.txt").read_text()
    log = (path / "train.log").read_text()
    assert f"resuming from the checkpoint at update {at}" in log
    assert (path / "eval.json").exists()
    assert [int(r["update"]) for r in rundir.read_metrics(path)] == list(range(1, 101))


@pytest.mark.parametrize(
    "args, match",
    [
        (["--seeds", "0", "-1"], "cell hgs/vrbfn/seed-1: SEED must be >= 0, got -1"),
        (["--envs", "hgs", "pong"], "cell pong/vrbfn/seed0: unknown ENV 'pong'"),
        (["--methods", "cnnx"], "unknown METHOD 'cnnx'; valid: vrbfn, cnn"),
        (["--cpus-per-cell", "0"], "cpus_per_cell must be > 0"),
        (["--", "--ppo.lr", "abc"], "--ppo.lr"),
    ],
)
def test_bad_arguments_exit_2_with_one_line_before_anything_starts(
    args, match, tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    assert S.main(args) == 2
    err = capsys.readouterr().err
    assert match in err
    assert len(err.strip().splitlines()) == 1, err
    assert not ray.is_initialized() and not (tmp_path / "runs").exists()


# -- aggregation -------------------------------------------------------------------------------


def test_aggregate_pools_the_seeds_as_computed_by_hand(tmp_path):
    root = tmp_path / "results"
    fixture_run(root, "hgs", "vrbfn", 0, [1.0, 3.0], sample=[10.0, 10.0])
    fixture_run(root, "hgs", "vrbfn", 1, [5.0, 7.0])
    fixture_run(root, "dtc", "vrbfn", 0, [2.0, 4.0, 6.0])
    fixture_run(root, "hgs", "cnn", 0, [9.0], steps=5000)  # another budget: not pooled
    abl = fixture_run(root, "mwh", "vrbfn", 0, [1.0])  # moved under ablations/: not a cell
    (root / "mwh/vrbfn/ablations").mkdir()
    abl.rename(root / "mwh/vrbfn/ablations/seed0")
    # The same cell under a second root: the first root wins.
    fixture_run(tmp_path / "runs", "hgs", "vrbfn", 0, [100.0, 100.0])

    runs = tables.find_runs([root, tmp_path / "runs"])
    assert [(r.env, r.method, r.seed) for r in runs] == [
        ("dtc", "vrbfn", 0),
        ("hgs", "cnn", 0),
        ("hgs", "vrbfn", 0),
        ("hgs", "vrbfn", 1),
    ]
    t1 = tables.table1(runs)
    hgs = t1.cells["vrbfn"]["hgs"]
    # Episodes 1, 3, 5, 7: mean 4, population std sqrt(5); seed means 2 and 6: sd 2 sqrt(2).
    assert hgs["seeds"] == 2 and hgs["episodes"] == 4
    assert hgs["mean"] == pytest.approx(4.0) and hgs["std"] == pytest.approx(math.sqrt(5))
    assert hgs["seed_mean_std"] == pytest.approx(2 * math.sqrt(2))
    assert t1.cells["vrbfn"]["dtc"]["std"] == pytest.approx(math.sqrt(8 / 3))
    assert t1.cells["cnn"]["hgs"] is None and t1.cells["vrbfn"]["mwh"] is None
    assert tables.table1(runs, steps=None).cells["cnn"]["hgs"]["mean"] == 9.0
    sampled = tables.table1(runs, policy="sample").cells["vrbfn"]["hgs"]
    assert sampled["seeds"] == 1 and sampled["mean"] == 10.0

    out = tmp_path / "tables"
    argv = ["--roots", str(root), "--out", str(out), "--tables", "table1"]
    assert aggregate.main(argv) == 0
    md = (out / "table1.md").read_text()
    kind = tables.machine_id(tables.machine_type(record.machine()))
    row = (
        f"| VRBFN | 4 +- 1.63 (1 seed) on {kind} | 18.7 +- 3.7 | 4 +- 2.24 (2 seeds; seed means "
        f"sd 2.83); seeds' mean 4 [2, 6] on {kind} |"
    )
    assert row in md, md
    assert f"Machine types (CPU model and the flags XLA compiles for): {kind}: " in md
    assert "| CNN | no run | 10.5 +- 4.8 | no run |" in md
    js = json.loads((out / "table1.json").read_text())
    assert js["cells"]["vrbfn"]["hgs"]["seeds"] == 2 and "commit" in js


def test_a_labelled_variant_lives_apart_and_has_its_own_row(tmp_path, capsys):
    from experiments import train as cli

    root = tmp_path / "results"
    args = ["--env", "hgs", "--method", "cnn", "--runs", str(root), "--label", "ppo_frozen"]
    cfg = cli.parse([*args, "--ppo.lr", "3e-4"])
    assert rundir.run_path(cfg) == (root / "hgs" / "cnn-ppo_frozen" / "seed0").resolve()
    assert cli.main([*args[:-1], "frozen/../x", "--steps", "64"]) == 2
    assert "--label 'frozen/../x': use letters, digits" in capsys.readouterr().err
    # A sweep's cell is named as its run directory is: in its log lines, records, Ray tasks.
    sweep = S.SweepConfig(envs=("hgs",), methods=("cnn",), seeds=(2,), runs=str(root))
    [(cell, cell_cfg)] = S.plan(sweep, ["--label", "ppo_frozen"])
    assert str(cell) == "hgs/cnn-ppo_frozen/seed2" and cell_cfg.label == "ppo_frozen"
    assert S.cell_argv(sweep, cell, [])[:6] == ["--env", "hgs", "--method", "cnn", "--seed", "2"]
    fixture_run(root, "hgs", "cnn", 0, [10.0])
    fixture_run(root, "hgs", "cnn", 0, [30.0], label="ppo_frozen")
    fixture_run(root, "hgs", "cnn", 1, [50.0], label="ppo_frozen")
    runs = tables.find_runs([root])
    assert [(r.row, r.seed) for r in runs] == [
        ("cnn", 0),
        ("cnn-ppo_frozen", 0),
        ("cnn-ppo_frozen", 1),
    ]
    t1 = tables.table1(runs)
    assert t1.rows[:3] == ("cnn", "cnn-ppo_frozen", "vrbfn")
    assert t1.row_labels[1] == "CNN (ppo_frozen)" and t1.cells["cnn"]["hgs"]["mean"] == 10.0
    assert t1.cells["cnn-ppo_frozen"]["hgs"]["mean"] == 40.0
    assert t1.paper["cnn-ppo_frozen"]["hgs"] is None  # the paper has no such row
    # A label is part of the config: the unlabelled run is not the labelled one.
    assert C.differences({"label": ""}, {"label": "ppo_frozen"}) == ["label: '' -> 'ppo_frozen'"]


# -- an existing cluster, joined as the README says ---------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def loopback_head():
    """A Ray head of this test's own on the loopback address, with token authentication on,
    started as the README's recipe starts one (its ports apart from any other cluster here).
    Its ``RAY_TMPDIR`` stands for /tmp: there ``ray start`` notes the head's address, where a
    bare ``ray.init()`` on this machine would find it and join."""
    token = uuid.uuid4().hex
    temp = tempfile.mkdtemp(prefix="rayhead", dir="/tmp")  # Ray's socket paths must be short
    env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": token, "RAY_TMPDIR": temp}
    env["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # a single host: stay on loopback
    port = _free_port()
    base = 20000 + port % 10000  # below the kernel's ephemeral range, where _free_port draws
    subprocess.run(
        [
            str(Path(sys.executable).parent / "ray"),
            *("start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}"),
            *("--num-cpus=2", "--disable-usage-stats", f"--temp-dir={temp}/ray"),
            f"--dashboard-port={_free_port()}",
            f"--ray-client-server-port={_free_port()}",
            f"--dashboard-agent-listen-port={_free_port()}",
            f"--min-worker-port={base}",
            f"--max-worker-port={base + 200}",
        ],
        env=env,
        check=True,
        capture_output=True,
        timeout=180,
    )
    try:
        yield f"127.0.0.1:{port}", token, env
    finally:
        import psutil

        mine = [
            p for p in psutil.process_iter(["cmdline"]) if temp in " ".join(p.info["cmdline"] or [])
        ]
        for p in mine:
            p.terminate()
        _, alive = psutil.wait_procs(mine, timeout=10)
        for p in alive:
            p.kill()
        shutil.rmtree(temp, ignore_errors=True)


def _sweep_cli(tmp_path, env, address, token, runs="runs"):
    env = {**env, "RAY_ADDRESS": address, "RAY_AUTH_TOKEN": token}
    args = ["--envs", "hgs", "--seeds", "0", "--steps", "384", "--eval-episodes", "2"]
    args += ["--runs", str(tmp_path / runs), "--cpus-per-cell", "1", "--no-sampled", "--", *TINY]
    return subprocess.run(
        [sys.executable, "-m", "experiments.sweep", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_a_sweep_joins_an_existing_cluster_with_its_token(tmp_path, loopback_head):
    address, token, env = loopback_head
    wrong = _sweep_cli(tmp_path, env, address, "not-the-token")
    assert wrong.returncode == 1
    lines = wrong.stderr.strip().splitlines()
    assert len(lines) == 1 and "refused this driver's token" in lines[0], wrong.stderr[-2000:]
    assert "RAY_AUTH_MODE=token RAY_AUTH_TOKEN=" in lines[0]
    assert not (tmp_path / "runs").exists()
    ok = _sweep_cli(tmp_path, env, address, token)
    assert ok.returncode == 0, ok.stderr[-3000:]
    assert "hgs/vrbfn/seed0: finished: greedy" in ok.stdout
    assert json.loads((tmp_path / "runs/hgs/vrbfn/seed0/eval.json").read_text())["episodes"] == 2
    # With no address, the sweep starts a cluster of its own rather than joining the one that
    # `ray start` left on this machine (which would ask for the token it is not given).
    bare = {k: v for k, v in env.items() if not k.startswith("RAY_AUTH")}
    solo = _sweep_cli(tmp_path, bare, "", "", runs="solo")
    assert solo.returncode == 0, solo.stderr[-3000:]
    assert "hgs/vrbfn/seed0: finished: greedy" in solo.stdout


def test_an_unreachable_cluster_is_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    res = _sweep_cli(tmp_path, env, f"127.0.0.1:{_free_port()}", "any")
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Ray cluster answers at 127.0.0.1:" in lines[0], res.stderr


def test_a_ray_start_that_times_out_is_one_line(tmp_path, monkeypatch, capsys):
    # Ray raises a bare Exception when its own processes do not come up in time (seen on a
    # loaded 2-core machine); the sweep says so in one line and exits 1, its cells untouched.
    def timed_out(**_):
        raise Exception(
            "The current node timed out during startup. This could happen because some of "
            "the raylet failed to startup or the GCS has become overloaded."
        )

    monkeypatch.setattr(ray, "init", timed_out)
    with pytest.raises(S.ClusterError, match="could not start its Ray cluster .*timed out"):
        S.start_ray(None)
    monkeypatch.chdir(tmp_path)
    argv = ["--envs", "hgs", "--seeds", "0", "--runs", str(tmp_path / "runs"), "--", *TINY]
    assert S.main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: the sweep could not start"), err
    assert "run the same command again" in err[0]
    assert not (tmp_path / "runs" / "hgs" / "vrbfn" / "seed0" / "metrics.csv").exists()

    def broken(**_):
        raise TypeError("a bug of ours, not Ray's start")

    monkeypatch.setattr(ray, "init", broken)  # a programming error keeps its traceback
    with pytest.raises(TypeError):
        S.start_ray(None)
