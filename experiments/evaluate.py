"""Re-evaluate a trained run with another policy or episode count, without retraining.

    python -m experiments.evaluate --env hgs --seed 0 --eval-policy sample [--eval-episodes 1000]

Takes the same flags as ``experiments.train`` (they locate the run and must match its config),
restores the run's last checkpoint and writes ``eval_<policy>.json`` beside its ``eval.json``.
"""

from __future__ import annotations

import sys

from experiments.train import parse
from vrbfn_jax import config as C
from vrbfn_jax import record
from vrbfn_jax import train as T


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    record.invoked("experiments.evaluate", argv)
    try:
        T.reevaluate(parse(argv, description=__doc__), log=lambda m: print(m, flush=True))
    except C.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
