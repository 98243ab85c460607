"""Benchmark of the whole training pipeline on hgs: end-to-end env-steps/s and where time goes.

Runs ``vrbfn_jax.train`` for a fixed number of steps (no evaluation) in scratch run directories,
in the trainer's default mode, with the env threads unpinned (``--no-pin-cpus``), with 2 worker
processes, acting in 2 actor processes (``--actors 2``), and (vrbfn) that with the tiled masks
(``--vrbfn.tile 8``), alternated. From the metrics it reports simulation, acting (of which
extraction, timed apart on the same batch size) and learning. The bare-engine throughput (a
``DoomGame`` loop with the same settings, one process per core) is measured in the same run as
the baseline. Writes ``results/bench_train.json``.

    python -m experiments.bench.train [--steps 51200] [--rounds 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import envs as bench_envs
from experiments.bench.common import time_call, write_result
from vrbfn_jax import config as C
from vrbfn_jax import rundir
from vrbfn_jax.agent import make_method
from vrbfn_jax.train import train

# The bare-engine baseline: a DoomGame loop in one process per core.
BARE_PROCESSES = 2
TILE = 8  # vrbfn.tile of the actors_tiled mode


def _run(cfg):
    """One training run in a scratch directory; its timed updates (the first compiles)."""
    cfg = dataclasses.replace(cfg, runs=tempfile.mkdtemp(prefix="bench_train_"))
    t0 = time.perf_counter()
    out = train(cfg, log=lambda m: None, progress=False)
    wall = time.perf_counter() - t0
    rows = rundir.read_metrics(out.path)[1:]
    shutil.rmtree(cfg.runs, ignore_errors=True)
    return rows, wall, cfg


def _combine(runs):
    rows = [r for run_rows, _, _ in runs for r in run_rows]
    cfg = runs[0][2]
    col = lambda k: np.array([float(r[k]) for r in rows])
    return {
        "rows": rows,
        "wall": sum(w for _, w, _ in runs),
        "steps": len(rows) * cfg.num_envs * cfg.rollout_steps,
        "loop_s": float(np.sum(cfg.num_envs * cfg.rollout_steps / col("steps_per_s"))),
        "sim": col("time_sim_s").sum(),
        "act": col("time_act_s").sum(),
        "learn": col("time_learn_s").sum(),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=51_200, help="steps per run")
    ap.add_argument("--env", default="hgs")
    ap.add_argument(
        "--method",
        default="vrbfn",
        choices=("vrbfn", "cnn", "cnn_auto", "cnn_rdm"),
        help="the method trained (auto and resnet need a cache or weights: not benched here)",
    )
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the two modes")
    args = ap.parse_args(argv)
    cfg = dataclasses.replace(
        C.defaults(args.method), env=args.env, steps=args.steps, eval_episodes=0
    )
    # The trainer's default (ViZDoom: envs stepped from threads in this process) against worker
    # processes, alternated in the same run: this machine's speed drifts by +-20% over minutes.
    modes = {
        "default": cfg,
        "unpinned": dataclasses.replace(cfg, pin_cpus=False),
        "workers": dataclasses.replace(cfg, num_workers=BARE_PROCESSES),
        "actors": dataclasses.replace(cfg, actors=BARE_PROCESSES),
    }
    if cfg.method == "vrbfn":  # and the tiled masks, which pay on one core's few frames
        tiled = dataclasses.replace(cfg.vrbfn, tile=TILE)
        modes["actors_tiled"] = dataclasses.replace(modes["actors"], vrbfn=tiled)
    timed = {m: [] for m in modes}
    for _ in range(args.rounds):
        for mode, mcfg in modes.items():
            timed[mode].append(_run(mcfg))
    res = {m: _combine(v) for m, v in timed.items()}
    rows, wall = res["default"]["rows"], res["default"]["wall"]
    steps_timed, loop_s = res["default"]["steps"], res["default"]["loop_s"]
    t_sim, t_act, t_learn = res["default"]["sim"], res["default"]["act"], res["default"]["learn"]

    # Extraction alone, on the batch the loop extracts at every step.
    enc = make_method(cfg)
    fixed = enc.init(jax.random.key(0), (cfg.obs_size, cfg.obs_size, 3)).fixed
    frames = jnp.asarray(
        np.random.default_rng(0).integers(
            0, 256, (cfg.num_envs, cfg.obs_size, cfg.obs_size, 3), dtype=np.uint8
        )
    )
    feats = jax.jit(enc.features)
    t_extract_call = time_call(lambda: feats(fixed, frames), reps=200)
    t_extract = t_extract_call * len(rows) * cfg.rollout_steps

    bare = bench_envs._bare(cfg.env, 8000, cfg.num_envs, BARE_PROCESSES)
    sps = steps_timed / loop_s
    sps_workers = res["workers"]["steps"] / res["workers"]["loop_s"]
    sps_unpinned = res["unpinned"]["steps"] / res["unpinned"]["loop_s"]
    sps_actors = res["actors"]["steps"] / res["actors"]["loop_s"]
    share = lambda r, k: round(r[k] / r["loop_s"], 3)
    split = lambda r: {
        "simulation": share(r, "sim"),
        "acting": share(r, "act"),
        "learning": share(r, "learn"),
    }
    tiled = {}
    if "actors_tiled" in res:
        r = res["actors_tiled"]
        sps_tiled = r["steps"] / r["loop_s"]
        tiled = {
            "actors_tiled_steps_per_s": round(sps_tiled, 1),
            "actors_tiled_to_default": round(sps_tiled / sps, 3),
            "actors_tiled_to_actors": round(sps_tiled / sps_actors, 3),
            "actors_tiled_time_share": split(r),
            "actors_tiled_ratio_to_bare_engine": round(sps_tiled / bare, 3),
        }
    workers = C.resolve(cfg).num_workers
    figures = {
        "settings": {
            "env": cfg.env,
            "method": cfg.method,
            "steps": args.steps,
            "num_envs": cfg.num_envs,
            "num_workers": workers,
            "rollout_steps": cfg.rollout_steps,
            "rounds": args.rounds,
        },
        "end_to_end_steps_per_s": round(sps, 1),
        "with_2_workers_steps_per_s": round(sps_workers, 1),
        "default_to_2_workers": round(sps / sps_workers, 3),
        "unpinned_steps_per_s": round(sps_unpinned, 1),
        "default_to_unpinned": round(sps / sps_unpinned, 3),
        "unpinned_time_share": split(res["unpinned"]),
        "actors_steps_per_s": round(sps_actors, 1),
        "actors_to_default": round(sps_actors / sps, 3),
        "actors_time_share": split(res["actors"]),
        "whole_run_wall_s": round(wall, 1),
        "time_share": {
            "simulation": round(t_sim / loop_s, 3),
            "extraction": round(t_extract / loop_s, 3),
            "acting_other": round((t_act - t_extract) / loop_s, 3),
            "learning": round(t_learn / loop_s, 3),
        },
        "bare_engine_steps_per_s": round(bare, 1),
        "ratio_to_bare_engine": round(sps / bare, 3),
        "actors_ratio_to_bare_engine": round(sps_actors / bare, 3),
        **tiled,
        "target": "ratio_to_bare_engine >= 0.30",
    }
    print(
        f"training pipeline on {cfg.env}, {cfg.num_envs} envs, {workers} workers "
        f"(0: stepped from threads in the trainer), {args.rounds} x {args.steps:,} steps"
    )
    print(f"  end to end        {sps:8.0f} env-steps/s")
    print(
        f"  with 2 workers    {sps_workers:8.0f} env-steps/s  "
        f"(default / workers = {figures['default_to_2_workers']})"
    )
    print(
        f"  unpinned          {sps_unpinned:8.0f} env-steps/s  "
        f"(default / unpinned = {figures['default_to_unpinned']})"
    )
    print(
        f"  with 2 actors     {sps_actors:8.0f} env-steps/s  "
        f"(actors / default = {figures['actors_to_default']}, "
        f"ratio to bare {figures['actors_ratio_to_bare_engine']})"
    )
    if tiled:
        print(
            f"  actors, tile {TILE}   {figures['actors_tiled_steps_per_s']:8.0f} env-steps/s  "
            f"(/ default = {figures['actors_tiled_to_default']}, ratio to bare "
            f"{figures['actors_tiled_ratio_to_bare_engine']})"
        )
    print(f"  bare engine       {bare:8.0f} env-steps/s  (ratio {figures['ratio_to_bare_engine']})")
    for k, v in figures["time_share"].items():
        print(f"  {k:<17} {100 * v:7.1f} %")
    path = write_result(
        "bench_train" if cfg.method == "vrbfn" else f"bench_train_{cfg.method}",
        figures,
        f"python -m experiments.bench.train --method {cfg.method} --steps {args.steps} "
        f"--rounds {args.rounds}",
    )
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
