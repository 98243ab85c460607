"""Keep the agent of a run trained before agents were kept: ``agent.safetensors`` from its last
checkpoint, then (``--verify``) its test episodes run again from that file alone and compared
with its ``eval.json`` and ``eval_sample.json``.

    python -m experiments.tools.keep_agent --env loc --method vrbfn --seed 0 --runs runs [--verify]

Takes the flags of ``experiments.train`` (they locate the run and must match its config). Exit 1
if ``--verify`` finds an evaluation that the kept agent does not repeat.
"""

from __future__ import annotations

import sys

from experiments.train import guard, parse, split_debug
from vrbfn_jax import evaluate as E
from vrbfn_jax import record


def main(argv=None) -> int:
    argv, debug = split_debug(sys.argv[1:] if argv is None else argv)
    verify = "--verify" in argv
    argv = [a for a in argv if a != "--verify"]
    record.invoked("experiments.tools.keep_agent", argv)

    def body() -> int:
        cfg = parse(argv, description=__doc__)
        log = lambda m: print(m, flush=True)  # noqa: E731
        E.keep_from_checkpoint(cfg, log)
        if verify and (diffs := E.verify_kept(cfg, log)):
            print(f"error: the kept agent does not repeat {'; '.join(diffs)}", file=sys.stderr)
            return 1
        return 0

    return guard(body, debug)


if __name__ == "__main__":
    sys.exit(main())
