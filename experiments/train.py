"""``make exp``: train a VRBFN + PPO agent (or a baseline) on one of the paper's five tasks,
then evaluate it.

    python -m experiments.train --env hgs --seed 0 [--method cnn] [--steps 1000000]
    python -m experiments.train --help        # every config field, documented

Methods (paper, section 5): vrbfn; cnn and cnn_auto (trained end to end, cnn_auto with a
reconstruction loss); auto (a pre-trained, frozen autoencoder); cnn_rdm (a random, frozen CNN);
resnet (torchvision's ResNet18, ImageNet weights given by --resnet.weights); random (uniform
random actions, no training). The PPO defaults of cnn and cnn_auto are the Atari ones (see
--ppo.*).

Exit status: 0 done (or already done), 1 stopped on a non-finite loss or a file that cannot be
read or written (a full disk, a damaged config.json: one line that says what to do; --debug or
VRBFN_DEBUG=1 adds the traceback), 2 bad arguments or a run directory in use by another command,
130 interrupted by Ctrl-C or SIGTERM (a checkpoint was saved; run the same command again to
resume).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
from collections.abc import Callable

from vrbfn_jax import config as C
from vrbfn_jax import record
from vrbfn_jax.rundir import DEBUG_ENV, CheckpointError, RunIOError, debug_asked, io_failure


def _one_line_tyro_error(text: str) -> str:
    """tyro draws a box around its error: a title, a rule, then the message. Keep the message."""
    lines = [ln.strip(" │╭╮╰╯─-|+\t") for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    return lines[1] if len(lines) > 1 else "could not parse the arguments; see --help"


def _method_of(argv: list[str]) -> str:
    """The --method given (the last one wins, as in tyro), or the default."""
    method = C.TrainConfig.method
    for i, a in enumerate(argv):
        if a == "--method" and i + 1 < len(argv):
            method = argv[i + 1]
        elif a.startswith("--method="):
            method = a.split("=", 1)[1]
    return method


def parse(argv: list[str], description: str | None = None) -> C.TrainConfig:
    """argv -> a validated config. The defaults depend on --method (see ``C.defaults``)."""
    method = _method_of(argv)
    if method not in C.METHODS:
        raise C.ConfigError(f"unknown METHOD {method!r}; valid: {', '.join(C.METHODS)}")
    cfg = cli(C.TrainConfig, argv, description or __doc__, default=C.defaults(method))
    return C.validate(cfg)


def cli(cls, argv: list[str], description: str, default=None):
    """``tyro.cli`` whose errors are one-line ConfigErrors; ``--help`` prints and exits."""
    import tyro

    if any(a in ("-h", "--help") for a in argv):
        return tyro.cli(cls, args=argv, default=default, description=description)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(err):
            return tyro.cli(cls, args=argv, default=default)
    except SystemExit as exc:
        if exc.code:
            raise C.ConfigError(_one_line_tyro_error(err.getvalue())) from None
        raise


def split_debug(argv: list[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--debug``, and whether a traceback was asked for (``--debug`` or
    ``VRBFN_DEBUG=1``)."""
    debug = "--debug" in argv or debug_asked()
    if debug:
        os.environ[DEBUG_ENV] = "1"  # the library's quieted writes show their output too
    return [a for a in argv if a != "--debug"], debug


def guard(body: Callable[[], int], debug: bool = False) -> int:
    """An entry point's body, its failures as one line on stderr: a bad setting (exit 2), a
    file that cannot be read or written, a full disk, no readable checkpoint (exit 1; the
    traceback too with ``debug``)."""
    try:
        return body()
    except C.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (CheckpointError, RunIOError, OSError) as err:
        if debug:
            raise
        line = io_failure(err, "accessing") if isinstance(err, OSError) else err
        print(f"error: {line} (--debug or {DEBUG_ENV}=1 shows the traceback)", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    argv, debug = split_debug(sys.argv[1:] if argv is None else argv)
    record.invoked("experiments.train", argv)

    def body() -> int:
        from vrbfn_jax.train import train

        outcome = train(parse(argv), log=lambda msg: print(msg, flush=True))
        return {"finished": 0, "already_done": 0, "nonfinite": 1, "interrupted": 130}[
            outcome.status
        ]

    return guard(body, debug)


if __name__ == "__main__":
    sys.exit(main())
