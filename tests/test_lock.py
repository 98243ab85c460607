"""One writer per run directory (``vrbfn_jax.lock``): refusals, stale locks, other hosts."""

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from experiments import evaluate as cli_eval
from experiments import train as cli
from vrbfn_jax import lock, rundir
from vrbfn_jax import train as T

ROOT = Path(__file__).resolve().parent.parent
# One update of 2 envs x 32 steps, no test episodes: the cheapest real run.
ONE = ["--env", "hgs", "--steps", "64", "--num-envs", "2", "--num-workers", "0"]
ONE += ["--rollout-steps", "32", "--eval-episodes", "0"]


def _holder_process(path: Path):
    """A live process of this host that holds ``path``'s lock until it is killed."""
    code = (
        "import sys, time; from pathlib import Path; from vrbfn_jax import lock; "
        "lock.acquire(Path(sys.argv[1])); print('held', flush=True); time.sleep(600)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_a_second_command_refuses_before_writing_anything(tmp_path, capsys):
    args = [*ONE, "--runs", str(tmp_path)]
    path = rundir.run_path(cli.parse(args))
    holder = _holder_process(path)
    try:
        assert cli.main(args) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert f"in use by pid {holder.pid} on host {socket.gethostname()} since " in err
        assert "wait for it to finish or stop it" in err
        assert sorted(os.listdir(path)) == [".lock"]  # nothing written
        # Evaluating it is refused the same way (once it holds a run).
        (path / "config.json").write_text(json.dumps({"config": {}}))
        assert cli_eval.main([*args, "--eval-policy", "sample"]) == 2
        assert "in use by pid" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.slow
def test_two_trainings_at_once_the_first_finishes_unharmed(tmp_path):
    args = [*ONE, "--steps", "384", "--eval-episodes", "2", "--runs", str(tmp_path)]
    path = rundir.run_path(cli.parse(args))
    out = (tmp_path / "first.txt").open("w")
    first = subprocess.Popen(
        [sys.executable, "-m", "experiments.train", *args], cwd=ROOT, stdout=out, stderr=out
    )
    try:
        deadline = time.time() + 120  # a guard against a hang, not a timing
        while not (path / ".lock").exists():
            assert time.time() < deadline and first.poll() is None
            time.sleep(0.05)
        second = subprocess.run(
            [sys.executable, "-m", "experiments.train", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert first.wait(timeout=300) == 0
    finally:
        first.kill()
    assert second.returncode == 2 and second.stderr.count("\n") == 1
    assert f"in use by pid {first.pid}" in second.stderr
    ev = json.loads((path / "eval.json").read_text())
    assert ev["episodes"] == 2
    assert [int(r["update"]) for r in rundir.read_metrics(path)] == [1, 2, 3, 4, 5, 6]
    assert not (path / ".lock").exists()


@pytest.mark.slow
def test_a_dead_holders_lock_is_taken_over_with_a_warning(tmp_path):
    cfg = cli.parse([*ONE, "--runs", str(tmp_path)])
    path = rundir.run_path(cfg)
    path.mkdir(parents=True)
    stale = {"host": socket.gethostname(), "pid": _dead_pid(), "since": "earlier"}
    (path / ".lock").write_text(json.dumps(stale))
    logs = []
    assert T.train(cfg, log=logs.append, progress=False).status == "finished"
    assert any(
        m.startswith("warning: taking over the lock") and "process is gone" in m for m in logs
    )
    assert not (path / ".lock").exists()


@pytest.mark.slow
def test_a_lock_from_another_host_is_refused_until_break_lock(tmp_path):
    cfg = cli.parse([*ONE, "--runs", str(tmp_path)])
    path = rundir.run_path(cfg)
    path.mkdir(parents=True)
    # A paused process on node-b is not a dead one: its pid means nothing here.
    (path / ".lock").write_text(json.dumps({"host": "node-b", "pid": 1, "since": "then"}))
    with pytest.raises(lock.RunLocked, match="on host node-b .* pass --break-lock"):
        T.train(cfg, log=lambda m: None, progress=False)
    assert sorted(os.listdir(path)) == [".lock"]
    broken = cli.parse([*ONE, "--runs", str(tmp_path), "--break-lock"])
    logs = []
    assert T.train(broken, log=logs.append, progress=False).status == "finished"
    assert any("taking over the lock" in m and "--break-lock" in m for m in logs)
    # break_lock is how a run is driven, not what it computes: the run is the same config.
    assert T.finished(cfg) is not None


def test_the_lock_is_reentrant_and_knows_a_reused_pid(tmp_path):
    f = lock.acquire(tmp_path)
    assert lock.acquire(tmp_path) == f  # a sweep cell holds it across train and evaluate
    lock.release(f)
    assert f.exists()
    lock.check(tmp_path)  # this process's own lock does not refuse it
    lock.release(f)
    assert not f.exists()
    me = lock.me()
    assert lock.alive(me)
    assert not lock.alive({**me, "start": "1"})  # the same pid, another process
    assert not lock.alive({**me, "boot": "another-boot"})
    assert not lock.alive({**me, "pid": _dead_pid()})


def test_an_unreadable_lock_is_named(tmp_path):
    (tmp_path / ".lock").write_text("{not json")
    with pytest.raises(lock.RunLocked, match="unreadable lock file .* --break-lock"):
        lock.acquire(tmp_path)
    with pytest.raises(lock.RunLocked):
        lock.check(tmp_path)
    f = lock.acquire(tmp_path, break_lock=True, log=lambda m: None)
    assert json.loads(f.read_text())["pid"] == os.getpid()
    lock.release(f)


@pytest.mark.slow
def test_a_shared_cache_waits_for_its_holder(tmp_path):
    # auto's pretraining cache: a second auto run waits for the first rather than refusing.
    holder = _holder_process(tmp_path)
    threading.Timer(1.5, holder.kill).start()  # left unreaped a while: a zombie is not alive
    logs = []
    f = lock.acquire(tmp_path, log=logs.append, wait=True)
    holder.wait()
    assert logs[0].startswith(f"waiting for pid {holder.pid} on host {socket.gethostname()}")
    assert any("taking over" in m for m in logs[1:])  # the holder died: its lock is stale
    lock.release(f)
