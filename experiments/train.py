"""``make exp``: train a VRBFN + PPO agent on one of the paper's five tasks.

The pieces it connects land issue by issue (extractor, PPO learner, environments, pipeline).
Until the pipeline lands, this entry point says which part is missing and exits non-zero.
"""

from __future__ import annotations

import importlib.util
import sys

PIECES = {
    "vrbfn_jax.extract": "the VRBFN extractor",
    "vrbfn_jax.ppo": "the PPO learner",
    "vrbfn_jax.envs": "the ViZDoom and PyBullet environments",
    "vrbfn_jax.pipeline": "the training pipeline (host loop, checkpoints, logs, evaluation)",
}


def main(argv: list[str] | None = None) -> int:
    missing = [desc for mod, desc in PIECES.items() if importlib.util.find_spec(mod) is None]
    print(
        "make exp: not available yet; missing: " + "; ".join(missing) + ".",
        file=sys.stderr,
    )
    return 1


if __name__ == "__main__":
    sys.exit(main())
