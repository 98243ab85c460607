"""Shared test helpers and fixtures: every helper that more than one test module uses lives here."""

import atexit
import contextlib
import json
import logging
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import pytest

from vrbfn_jax import agent as A
from vrbfn_jax import config as C
from vrbfn_jax import rundir
from vrbfn_jax.record import begin

ROOT = Path(__file__).resolve().parent.parent


def _share_compilations():
    """One XLA compilation cache on disk for the whole test run: its processes (the xdist
    workers, the CLI runs, the Ray workers) compile the same small agents over and over, and
    that compilation is most of a small run's time. A cached executable is the one XLA made, so
    results are those of a fresh compile. The cache starts empty with each run (the process that
    loads this file first makes it, the processes it starts inherit it) and goes with it."""
    path = os.environ.get("VRBFN_TEST_JAX_CACHE")
    if path is None:
        path = tempfile.mkdtemp(prefix="vrbfn-test-jax-cache-")
        os.environ["VRBFN_TEST_JAX_CACHE"] = path
        atexit.register(shutil.rmtree, path, True)
    settings = {
        "jax_compilation_cache_dir": path,
        "jax_persistent_cache_min_compile_time_secs": 0,
        "jax_persistent_cache_min_entry_size_bytes": -1,
    }
    for name, value in settings.items():
        os.environ[name.upper()] = str(value)  # for the processes the tests start
        jax.config.update(name, value)


_share_compilations()


def _own_ray():
    """The suite's sweeps start Ray clusters of their own, whatever cluster the shell that runs
    ``make test`` has joined (the README's ``RAY_ADDRESS`` and token): a test must neither submit
    cells to a user's cluster nor fail because that cluster is down. The tests of joining a
    cluster start one and pass its address themselves."""
    for name in ("RAY_ADDRESS", "RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"):
        os.environ.pop(name, None)


_own_ray()


@contextlib.contextmanager
def compile_log():
    """Collects the messages that JAX logs for each compilation inside the block."""
    messages: list[str] = []

    class _Handler(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if "Compiling" in msg or "compil" in msg.lower():
                messages.append(msg)

    handler = _Handler(level=logging.DEBUG)
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    try:
        with jax.log_compiles(True):
            yield messages
    finally:
        logger.removeHandler(handler)


@pytest.fixture(autouse=True, scope="session")
def _fault_hook():
    """The host loop's fault injection (``tests/faults.py``), acting where VRBFN_FAULT is set."""
    from tests import faults

    faults.install()


@pytest.fixture(scope="session")
def resnet_weights(tmp_path_factory):
    """A randomly initialised torchvision resnet18 (batch-norm statistics made non-trivial),
    saved as a .pth and converted by the project's converter."""
    import torch

    from experiments.tools import convert_resnet
    from tests.torch_cpu import import_torchvision

    tv = import_torchvision()
    torch.manual_seed(0)
    net = tv.models.resnet18()
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    d = tmp_path_factory.mktemp("resnet")
    torch.save(net.state_dict(), d / "resnet18.pth")
    assert convert_resnet.main([str(d / "resnet18.pth"), str(d / "resnet18.safetensors")]) == 0
    return net.eval(), d / "resnet18.safetensors"


# 2 envs x 32 steps = 64 per update; 6 updates; checkpoints every 2.
SMALL = [
    "--env",
    "hgs",
    "--steps",
    "384",
    "--num-envs",
    "2",
    "--num-workers",
    "0",
    "--rollout-steps",
    "32",
    "--checkpoint-every",
    "2",
    "--eval-episodes",
    "3",
]


def quiet(msg):
    """A log that says nothing."""


def run_cli(args, tmp, env_extra=None, new_session=False):
    """Runs the CLI. Output goes through files: simulators that outlive a killed parent for a
    moment would hold a pipe open. ``new_session`` gives it a process group of its own, as a
    terminal's foreground job has."""
    env = {**os.environ, **(env_extra or {})}
    tmp = Path(tmp)
    tmp.mkdir(parents=True, exist_ok=True)
    with (tmp / "stdout.txt").open("w+") as out, (tmp / "stderr.txt").open("w+") as err:
        proc = subprocess.run(
            [sys.executable, "-m", "tests.faults" if "VRBFN_FAULT" in env else "experiments.train"]
            + list(args),
            stdout=out,
            stderr=err,
            cwd=ROOT,
            env=env,
            timeout=300,
            start_new_session=new_session,
        )
        out.seek(0)
        err.seek(0)
        return subprocess.CompletedProcess(proc.args, proc.returncode, out.read(), err.read())


def exits_2_with_one_line(args: list[str], match: str, capsys, main=None) -> None:
    """``experiments.train`` (or another entry point's ``main``) refuses ``args`` with exit
    status 2 and one line holding ``match``."""
    from experiments import train as cli

    assert (main or cli.main)(args) == 2
    err = capsys.readouterr().err
    assert match in err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


def killed_and_resumed(args: list[str], tmp) -> tuple[Path, Path, C.TrainConfig]:
    """The CLI run of ``args`` twice: whole under ``tmp/a``, and under ``tmp/b`` killed (SIGKILL)
    at update 3, then resumed from its checkpoint at update 2. Returns both run directories and
    the config (without ``--runs``' value mattering)."""
    runs_a, runs_b = str(Path(tmp) / "a"), str(Path(tmp) / "b")
    assert run_cli([*args, "--runs", runs_a], tmp).returncode == 0
    killed = run_cli([*args, "--runs", runs_b], tmp, {"VRBFN_FAULT": "kill@3"})
    assert killed.returncode == -9
    resumed = run_cli([*args, "--runs", runs_b], tmp)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from the checkpoint at update 2" in resumed.stdout
    from experiments import train as cli

    cfg = cli.parse([*args, "--runs", runs_a])
    path_b = rundir.run_path(cli.parse([*args, "--runs", runs_b]))
    return rundir.run_path(cfg), path_b, cfg


def restore_last(path: Path, cfg: C.TrainConfig):
    """A freshly built agent, and the tree and counters of the run's last checkpoint."""
    agent = A.build(C.resolve(cfg))
    ck = rundir.Checkpoints(path)
    tree, meta = ck.restore(
        ck.latest(), {"state": agent.state, "fixed": agent.fixed, "key": agent.key}
    )
    ck.close()
    return agent, tree, meta


def final_params(path: Path, cfg: C.TrainConfig):
    """The train state and counters of a run's last checkpoint."""
    _, tree, meta = restore_last(path, cfg)
    return tree["state"], meta


def numbers(rows):
    """metrics.csv without the columns that time the machine."""
    return [{k: v for k, v in r.items() if k not in rundir.TIMING_FIELDS} for r in rows]


def fixture_run(root: Path, env, method, seed, episodes: list[float], sample=None, **cfg_kw):
    cfg = C.validate(C.TrainConfig(env=env, method=method, seed=seed, runs=str(root), **cfg_kw))
    path = rundir.run_path(cfg)
    rundir.write_config(path, cfg, begin())

    def ev(values, policy):
        n = len(values)
        mean = sum(values) / n
        std = math.sqrt(sum((v - mean) ** 2 for v in values) / n)
        stat = {"mean": mean, "std": std}
        return {"policy": policy, "episodes": n, "native_return": stat, "return": stat}

    (path / "eval.json").write_text(json.dumps(ev(episodes, "greedy")))
    if sample:
        (path / "eval_sample.json").write_text(json.dumps(ev(sample, "sample")))
    return path
