"""Fault injection for the tests, through the host loop's ``train.AFTER_UPDATE`` hook.

After update N, ``VRBFN_FAULT=kill@N`` sends SIGKILL to the trainer, ``sigint@N`` SIGINT,
``sigterm@N`` SIGTERM, ``groupint@N`` SIGINT to its whole process group (as a terminal's
Ctrl-C), ``simkill@N`` SIGKILL to one ViZDoom simulator and ``actorkill@N`` SIGKILL to actor 0
(with ``--actors``). Unset, the hook does nothing.

- in the test process: :func:`install` (``conftest.py`` does, for every test);
- a training command: ``python -m tests.faults ARGS`` is ``python -m experiments.train ARGS``
  with the hook installed;
- a sweep's Ray workers: Ray's ``worker_process_setup_hook`` calls :func:`install`.
"""

from __future__ import annotations

import os
import signal
import sys

FAULT_ENV = "VRBFN_FAULT"


def inject(update: int, acting) -> None:
    spec = os.environ.get(FAULT_ENV)
    if not spec:
        return
    kind, at = spec.split("@")
    if int(at) != update:
        return
    if kind == "actorkill":
        os.kill(acting.pids[0], signal.SIGKILL)
    elif kind == "simkill":
        import psutil

        sims = [p for p in psutil.Process().children(recursive=True) if "vizdoom" in p.name()]
        sims[0].kill()
        psutil.wait_procs(sims[:1], timeout=5)
    elif kind == "groupint":
        os.killpg(os.getpgrp(), signal.SIGINT)
    else:
        sig = {"kill": signal.SIGKILL, "sigint": signal.SIGINT, "sigterm": signal.SIGTERM}[kind]
        os.kill(os.getpid(), sig)


def install() -> None:
    """Adds :func:`inject` to the host loop's hooks, once."""
    from vrbfn_jax import train

    if inject not in train.AFTER_UPDATE:
        train.AFTER_UPDATE.append(inject)


if __name__ == "__main__":
    from experiments import train as cli

    install()
    sys.exit(cli.main())
