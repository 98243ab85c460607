"""I/O failures end in one line and lose nothing: a missing root, damaged files, a full disk.

The full disk is injected through hooks the tests install (Orbax's save, the metrics row
writer), never through a mode of the library.
"""

import errno
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import chex
import orbax.checkpoint as ocp
import pytest

from experiments import sweep as S
from experiments import train as cli
from tests.conftest import ROOT, final_params, numbers, run_cli
from vrbfn_jax import record, rundir
from vrbfn_jax import train as T

# 2 envs x 32 steps a update, 6 updates, a checkpoint every 2, 2 test episodes.
SMALL = ["--env", "hgs", "--steps", "384", "--num-envs", "2", "--num-workers", "0"]
SMALL += ["--rollout-steps", "32", "--checkpoint-every", "2", "--eval-episodes", "2"]


def _args(root: Path) -> list[str]:
    return [*SMALL, "--runs", str(root)]


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run that every interrupted one must equal."""
    root = tmp_path_factory.mktemp("reference")
    cfg = cli.parse(_args(root))
    assert T.train(cfg, log=lambda m: None, progress=False).status == "finished"
    path = rundir.run_path(cfg)
    return cfg, numbers(rundir.read_metrics(path)), final_params(path, cfg)[0]


def _same_as(reference, root: Path) -> None:
    cfg, rows, state = reference
    path = rundir.run_path(cli.parse(_args(root)))
    assert numbers(rundir.read_metrics(path)) == rows
    chex.assert_trees_all_equal(final_params(path, cfg)[0], state)


def test_a_missing_or_unwritable_root_is_one_line(tmp_path, capsys):
    assert cli.main([*SMALL, "--runs", "/proc/nope"]) == 1
    line = _one_line(capsys)
    assert "/proc/nope" in line and "check --runs" in line
    (tmp_path / "afile").write_text("")
    assert cli.main([*SMALL, "--runs", str(tmp_path / "afile" / "runs")]) == 1
    assert "afile" in _one_line(capsys)


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["{not json", "half"])
def test_a_damaged_config_is_named_kept_and_overwrite_starts_afresh(tmp_path, capsys, damage):
    path = rundir.run_path(cli.parse(_args(tmp_path)))
    path.mkdir(parents=True)
    good = json.dumps({"config": {"env": "hgs"}, "version": "0.1.0"}, indent=2)
    text = damage if damage != "half" else good[: len(good) // 2]  # cut short by a crash
    (path / "config.json").write_text(text)
    assert cli.main(_args(tmp_path)) == 1
    line = _one_line(capsys)
    assert f"{path / 'config.json'} is unreadable (not JSON" in line
    assert "restore it, or pass --overwrite" in line
    assert (path / "config.json").read_text() == text  # nothing lost
    assert sorted(p.name for p in path.iterdir()) == ["config.json"]
    assert cli.main([*_args(tmp_path), "--overwrite", "--eval-episodes", "0"]) == 0
    assert rundir.read_config(path)["env"] == "hgs"


@pytest.mark.slow
def test_a_damaged_eval_or_metrics_file_is_named(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("VRBFN_DEBUG", "0")  # --debug below sets it; restored after the test
    args = [*_args(tmp_path), "--eval-episodes", "0", "--steps", "64"]
    assert cli.main(args) == 0
    path = rundir.run_path(cli.parse(args))
    capsys.readouterr()
    (path / "eval.json").write_text('{"episodes": 0')  # truncated
    assert cli.main(args) == 1
    assert f"{path / 'eval.json'} is unreadable" in _one_line(capsys)
    (path / "eval.json").unlink()
    (path / "metrics.csv").write_bytes(b"\x00\xff garbage\n")
    assert cli.main(args) == 1
    assert f"{path / 'metrics.csv'} is unreadable" in _one_line(capsys)
    # With --debug (or VRBFN_DEBUG=1), the traceback.
    with pytest.raises(rundir.RunIOError):
        cli.main([*args, "--debug"])


@pytest.mark.slow
def test_a_full_disk_during_a_checkpoint_keeps_the_last_good_one(
    tmp_path, capsys, monkeypatch, reference
):
    real = ocp.CheckpointManager.save

    def full(self, step, *a, **kw):
        if step == 4:  # Orbax's own words for it, after its temporary folder is made
            (Path(self.directory) / "4.orbax-checkpoint-tmp").mkdir()
            raise ValueError(
                "RESOURCE_EXHAUSTED: Error writing ... Failed to write 2584576 bytes to file 24:"
                " No space left on device [os_error_code='28']"
            )
        return real(self, step, *a, **kw)

    monkeypatch.setattr(ocp.CheckpointManager, "save", full)
    assert cli.main(_args(tmp_path)) == 1
    line = _one_line(capsys)
    path = rundir.run_path(cli.parse(_args(tmp_path)))
    assert f"no space left on the device while saving the checkpoint of update 4 in {path}" in line
    assert "free some space and run the same command again" in line
    assert sorted(p.name for p in (path / "checkpoints").iterdir()) == ["2"]  # no temporary
    monkeypatch.setattr(ocp.CheckpointManager, "save", real)  # space freed
    assert cli.main(_args(tmp_path)) == 0
    _same_as(reference, tmp_path)


@pytest.mark.slow
def test_a_full_disk_during_a_metrics_row_and_the_cut_line_is_repaired(
    tmp_path, capsys, monkeypatch, reference
):
    real = rundir.write_row

    def full(writer, file, row):
        if row["update"] == 3:
            file.write("1")  # the start of a row, cut short: it reads as update 1
            file.flush()
            raise OSError(errno.ENOSPC, "No space left on device")
        real(writer, file, row)

    monkeypatch.setattr(rundir, "write_row", full)
    assert cli.main(_args(tmp_path)) == 1
    line = _one_line(capsys)
    path = rundir.run_path(cli.parse(_args(tmp_path)))
    assert f"while writing update 3's row to {path / 'metrics.csv'}" in line
    assert (path / "metrics.csv").read_text().endswith("\n1")
    assert [r["update"] for r in rundir.read_metrics(path)] == ["1", "2"]
    monkeypatch.setattr(rundir, "write_row", real)
    assert cli.main(_args(tmp_path)) == 0
    _same_as(reference, tmp_path)  # rows 1 to 6 once each, as the uninterrupted run's


@pytest.mark.slow
def test_a_full_disk_during_the_evaluation_then_the_same_command_evaluates(
    tmp_path, capsys, monkeypatch, reference
):
    real = record.write_text

    def full(path, text):
        if Path(path).name == "eval.json":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, text)

    monkeypatch.setattr(record, "write_text", full)
    assert cli.main(_args(tmp_path)) == 1
    path = rundir.run_path(cli.parse(_args(tmp_path)))
    assert f"no space left on the device while writing {path / 'eval.json'}" in _one_line(capsys)
    assert not (path / "eval.json").exists() and not list(path.glob(".*.tmp"))
    monkeypatch.setattr(record, "write_text", real)
    assert cli.main(_args(tmp_path)) == 0
    _same_as(reference, tmp_path)
    assert json.loads((path / "eval.json").read_text())["episodes"] == 2


@pytest.mark.slow
@pytest.mark.xdist_group("ray")
def test_a_sweep_cell_with_a_damaged_file_shows_that_line(tmp_path):
    cfg = S.SweepConfig(envs=("hgs",), seeds=(0,), steps=1024, runs=str(tmp_path), eval_episodes=2)
    (cell, train_cfg), *_ = S.plan(cfg, [])
    path = rundir.run_path(train_cfg)
    path.mkdir(parents=True)
    (path / "config.json").write_text("{not json")
    logs = []
    (result,) = S.sweep(cfg, [], log=logs.append)
    assert result.status == "failed" and f"{path / 'config.json'} is unreadable" in result.error
    assert any(f"| {cell} | failed: {result.error} |" in m for m in logs)


# -- a real full disk: a 3 MB tmpfs ------------------------------------------------------------

RACE = """
import shutil, sys, time
from pathlib import Path
import jax.numpy as jnp, numpy as np
from vrbfn_jax import rundir

root = Path(sys.argv[1])
# 200 arrays of 64 kB: a 13 MB tree, whose save fails with many of its writes still in flight.
tree = {f"a{i}": jnp.asarray(np.random.default_rng(i).random((16, 1024), np.float32))
        for i in range(200)}
for k in range(int(sys.argv[2])):
    ck = rundir.Checkpoints(root / f"r{k}")
    try:
        ck.save(1, tree, {"update": 1})
        raise SystemExit("the save did not fail")
    except rundir.RunIOError as err:
        assert "no space left on the device" in str(err), err
    ck.close()
    shutil.rmtree(root / f"r{k}")
time.sleep(1.0)  # TensorStore's late callbacks would print by now
print("done")
"""


@pytest.mark.parametrize("debug", ["", "1"])
def test_orbax_s_log_of_a_failed_write_thread_is_left_to_the_save_s_one_line(monkeypatch, debug):
    # The race of the full tmpfs below: a write thread that fails after its save has raised
    # logged its traceback after the one-line error, once the logger's level was restored.
    monkeypatch.setenv("VRBFN_DEBUG", debug)
    seen = []
    handler = logging.Handler()
    handler.emit = lambda record: seen.append(record.getMessage())
    absl = logging.getLogger("absl")
    absl.addHandler(handler)
    try:
        absl.error(
            "[process=%d][thread=%s][operation_id=%s] _SignalingThread.run()"
            " raised an exception: %s",
            0,
            "array_type_handler",
            1,
            "RESOURCE_EXHAUSTED: No space left on device",
        )
        absl.error("another error")
    finally:
        absl.removeHandler(handler)
    assert seen[-1] == "another error"
    assert len(seen) == (2 if debug else 1), seen


@pytest.fixture
def tmpfs_3mb(tmp_path):
    """A real 3 MB tmpfs, unmounted after the test; skipped where mounting one is not allowed."""
    d = tmp_path / "tmpfs"
    d.mkdir()
    mount = ["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(d)]
    try:
        got = subprocess.run(mount, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"cannot mount a tmpfs here ({err})")
    if got.returncode:
        why = got.stderr.strip() or f"mount exited {got.returncode}"
        pytest.skip(f"cannot mount a tmpfs here (needs root and CAP_SYS_ADMIN): {why}")
    yield d
    subprocess.run(["umount", "-l", str(d)], capture_output=True, timeout=30)


@pytest.mark.slow
def test_failed_saves_on_a_full_tmpfs_leave_no_late_tracebacks(tmpfs_3mb):
    # Orbax closed each save's event loop with writes in flight: without the drain, these 20
    # failed saves printed 65 to 123 "Event loop is closed" tracebacks after their errors.
    got = subprocess.run(
        [sys.executable, "-c", RACE, str(tmpfs_3mb), "20"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert got.returncode == 0 and got.stdout.strip() == "done", got.stderr[-2000:]
    assert "Traceback" not in got.stderr and "Event loop is closed" not in got.stderr, got.stderr


@pytest.mark.slow
def test_a_full_tmpfs_prints_one_line_every_time_then_the_command_resumes(tmp_path, tmpfs_3mb):
    args = _args(tmpfs_3mb)
    path = rundir.run_path(cli.parse(args))
    for i in range(3):  # the race showed in one run of three
        shutil.rmtree(tmpfs_3mb / "hgs", ignore_errors=True)
        got = run_cli(args, tmp_path / f"try{i}")
        assert got.returncode == 1, got.stderr
        lines = got.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in got.stderr, got.stderr
        assert lines[0].startswith("error: no space left on the device while saving the checkpoint")
    # The space freed (the tmpfs grown), the same command resumes and finishes.
    grow = ["mount", "-o", "remount,size=256m", str(tmpfs_3mb)]
    subprocess.run(grow, check=True, capture_output=True, timeout=30)
    got = run_cli(args, tmp_path / "resumed")
    assert got.returncode == 0, got.stderr
    assert (path / "eval.json").exists() and (path / "agent.safetensors").exists()
