"""Re-evaluate a trained run with another policy or episode count, without retraining.

    python -m experiments.evaluate --env hgs --seed 0 --eval-policy sample [--eval-episodes 1000]

Takes the same flags as ``experiments.train`` (they locate the run and must match its config),
restores the run's last checkpoint and writes ``eval_<policy>.json`` beside its ``eval.json``.
"""

from __future__ import annotations

import sys

from experiments.train import guard, parse, split_debug
from vrbfn_jax import evaluate as E
from vrbfn_jax import record


def main(argv=None) -> int:
    argv, debug = split_debug(sys.argv[1:] if argv is None else argv)
    record.invoked("experiments.evaluate", argv)

    def body() -> int:
        E.reevaluate(parse(argv, description=__doc__), log=lambda m: print(m, flush=True))
        return 0

    return guard(body, debug)


if __name__ == "__main__":
    sys.exit(main())
