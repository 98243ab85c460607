"""Re-evaluate a trained run with another policy or episode count, without retraining.

    python -m experiments.evaluate --env hgs --seed 0 --eval-policy sample [--eval-episodes 1000]

Takes the same flags as ``experiments.train`` (they locate the run and must match its config),
restores the run's last checkpoint and writes ``eval_<policy>.json`` beside its ``eval.json``.
"""

from __future__ import annotations

import json
import sys

from experiments.train import parse
from vrbfn_jax import config as C
from vrbfn_jax import rundir
from vrbfn_jax import train as T


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg = parse(argv, description=__doc__)
        path = rundir.run_path(cfg)
        saved = rundir.read_config(path)
        if saved is None:
            raise C.ConfigError(f"no run in {path}; train it first with experiments.train")
        diffs = C.differences(saved, C.to_dict(cfg))
        if diffs:
            raise C.ConfigError(f"{path} holds a different config ({'; '.join(diffs)})")
    except C.ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if cfg.method == "random":
        print("error: METHOD=random has nothing to re-evaluate", file=sys.stderr)
        return 2
    probe = T.VectorEnv(cfg.env, 1, 0, env_kwargs=C.env_kwargs(cfg))
    agent = T.build_agent(cfg, probe.single_observation_space.shape, probe.single_action_space)
    probe.close()
    ckpt = rundir.Checkpoints(path)
    latest = ckpt.latest()
    if latest != C.num_updates(cfg):
        print(f"error: {path} is not fully trained (last checkpoint: {latest})", file=sys.stderr)
        return 2
    tree, _ = ckpt.restore(latest, {"state": agent.state, "fixed": agent.fixed, "key": agent.key})
    ckpt.close()
    ev = T.run_eval(cfg, agent, tree["state"], tree["fixed"], tree["key"])
    out = path / f"eval_{cfg.eval_policy}.json"
    out.write_text(json.dumps(ev, indent=2) + "\n")
    print(f"eval: {T._format_eval(ev)}\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
