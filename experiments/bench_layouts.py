"""What would acting inside the env processes buy? A prototype layout, timed against the trainer.

The trainer acts in one place: each step it extracts and runs the heads on all N frames in this
process (both CPUs, through XLA's thread pool), then hands the actions to the env threads. The
two phases take turns, and on a 2-core VM neither keeps both CPUs busy (issue 11). The prototype
here is the layout of Sample Factory's rollout workers: W actor processes, each pinned to its
share of the CPUs with its own N/W envs and its own JAX (whose thread pool has that share), step
and act on their envs alone, for a whole rollout; the main process runs PPO's update on the
gathered batch and sends the new params back. PPO is unchanged: same rollout, same update.

Two prototype modes, timed alternately with the real trainer (``vrbfn_jax.train``) in one run:

- ``actors``: each actor acts on its own N/W frames (a batch of N/W). Not bit-identical to the
  trainer: XLA's products on a batch of 4 round differently from the same rows of a batch of 8.
- ``actors_padded``: each actor acts on a batch of N with its own frames at their rows and
  zeros elsewhere. Bit-identical rows (checked here), at the cost of a batch-N extraction each.

Not a product path: no fault handling, no checkpoints, no episodes logged. It measures what the
layout could reach, for the decision in issue 11. The bare engine is timed in the same run.
Writes ``results/bench_layouts.json``.

    python -m experiments.bench_layouts [--steps 51200] [--rounds 2] [--actors 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import time

import numpy as np

from experiments import bench_envs, bench_train
from experiments._bench import write_result
from vrbfn_jax import config as C

BARE_PROCESSES = 2


def _actor(conn, cfg, w, n_actors, cpus, padded):
    """One actor process: its envs, its JAX; per message ``(state, update)``, one rollout."""
    if cpus:
        os.sched_setaffinity(0, cpus)  # before JAX starts, so its thread pool has these CPUs
    import jax

    from vrbfn_jax import envs
    from vrbfn_jax.envs.vector import _env_seeds
    from vrbfn_jax.train import build_agent

    n, per = cfg.num_envs, cfg.num_envs // n_actors
    lo, hi = w * per, (w + 1) * per
    kwargs = C.env_kwargs(cfg)
    own = [envs.make(cfg.env, **kwargs) for _ in range(per)]
    seeds = _env_seeds(cfg.seed, n)[lo:hi]
    obs = np.stack([e.reset(seed=s)[0] for e, s in zip(own, seeds, strict=True)])
    agent = build_agent(cfg, obs.shape[1:], own[0].action_space)
    fixed, k_act = agent.fixed, jax.random.fold_in(agent.key, 0)
    rows = slice(lo, hi) if padded else slice(0, per)
    frames = np.zeros((n if padded else per, *obs.shape[1:]), np.uint8)
    t_len = cfg.rollout_steps
    conn.send("ready")
    while (msg := conn.recv()) is not None:
        state, u = msg
        state = jax.device_put(state)  # once per rollout, not at every step
        out = {
            "feats": np.zeros((t_len, per, *agent.inputs.shape), agent.inputs.dtype),
            "actions": np.zeros((t_len, per), np.int32),
            "logp": np.zeros((t_len, per), np.float32),
            "values": np.zeros((t_len, per), np.float32),
            "rewards": np.zeros((t_len, per), np.float32),
            "term": np.zeros((t_len, per), bool),
            "trunc": np.zeros((t_len, per), bool),
            "final_values": np.zeros((t_len, per), np.float32),
        }
        t_act = t_sim = 0.0
        for t in range(t_len):
            t0 = time.perf_counter()
            frames[rows] = obs
            a, lp, v, x = jax.device_get(
                agent.policy_step(state, fixed, frames, k_act, np.int32(u * t_len + t))
            )
            a, lp, v, x = a[rows], lp[rows], v[rows], x[rows]
            t1 = time.perf_counter()
            finals = []
            for i, env in enumerate(own):
                o, r, te, tr, _ = env.step(int(a[i]))
                out["rewards"][t, i], out["term"][t, i], out["trunc"][t, i] = r, te, tr
                if tr:
                    finals.append((i, o))
                if te or tr:
                    o, _ = env.reset()
                obs[i] = o
            t2 = time.perf_counter()
            for i, o in finals:
                frames[rows] = obs
                frames[rows][i] = o
                out["final_values"][t, i] = np.asarray(agent.value_of(state, fixed, frames))[rows][
                    i
                ]
            out["feats"][t], out["actions"][t], out["logp"][t], out["values"][t] = x, a, lp, v
            t_act += t1 - t0 + time.perf_counter() - t2
            t_sim += t2 - t1
        frames[rows] = obs
        last = np.asarray(agent.value_of(state, fixed, frames))[rows]
        conn.send((out, last, t_act, t_sim))
    for env in own:
        env.close()


def _prototype(cfg, n_actors, padded, steps):
    """Trains ``steps`` with actor processes; steps/s over the rollouts after the first."""
    import jax

    from vrbfn_jax import bridge, envs
    from vrbfn_jax.train import build_agent

    probe = envs.make(cfg.env, **C.env_kwargs(cfg))
    agent = build_agent(cfg, probe.observation_space.shape, probe.action_space)
    probe.close()
    ctx = mp.get_context("forkserver")
    cpus = sorted(os.sched_getaffinity(0))
    procs, conns = [], []
    for w in range(n_actors):
        parent, child = ctx.Pipe()
        share = cpus[w * len(cpus) // n_actors : max((w + 1) * len(cpus) // n_actors, 1)]
        p = ctx.Process(target=_actor, args=(child, cfg, w, n_actors, share, padded), daemon=True)
        p.start()
        procs.append(p)
        conns.append(parent)
    for c in conns:
        assert c.recv() == "ready"
    n, t_len = cfg.num_envs, cfg.rollout_steps
    per = n // n_actors
    state, k_upd = agent.state, jax.random.fold_in(agent.key, 1)
    buf = bridge.RolloutBuffer(t_len, n, agent.inputs.shape, agent.inputs.dtype)
    timed = {"loop": 0.0, "collect": 0.0, "learn": 0.0, "act": 0.0, "sim": 0.0, "steps": 0}
    try:
        for u in range(C.num_updates(cfg)):
            t0 = time.perf_counter()
            host_state = jax.device_get(state)
            for c in conns:
                c.send((host_state, u))
            parts = [c.recv() for c in conns]
            t1 = time.perf_counter()
            lasts = []
            for w, (out, last, _, _) in enumerate(parts):
                cols = slice(w * per, (w + 1) * per)
                buf.obs[:, cols], buf.actions[:, cols] = out["feats"], out["actions"]
                buf.log_probs[:, cols], buf.values[:t_len, cols] = out["logp"], out["values"]
                buf.rewards[:, cols], buf.terminated[:, cols] = out["rewards"], out["term"]
                buf.truncated[:, cols], buf.final_values[:, cols] = (
                    out["trunc"],
                    out["final_values"],
                )
                lasts.append(last)
            batch = buf.finish(np.concatenate(lasts))
            state, m = agent.learner.update(state, batch, jax.random.fold_in(k_upd, u))
            jax.block_until_ready(state)
            t2 = time.perf_counter()
            if u == 0:
                continue  # compiles
            timed["loop"] += t2 - t0
            timed["collect"] += t1 - t0
            timed["learn"] += t2 - t1
            timed["act"] += max(p[2] for p in parts)
            timed["sim"] += max(p[3] for p in parts)
            timed["steps"] += n * t_len
    finally:
        for c in conns:
            c.send(None)
        for p in procs:
            p.join(timeout=30)
    return timed


def _padded_rows_equal(cfg, n_actors) -> bool:
    """Whether the padded actors' rows equal the trainer's batch-N policy step, bit for bit
    (one batch of random frames, each actor's rows computed in its own process)."""
    import jax

    from vrbfn_jax import envs
    from vrbfn_jax.train import build_agent

    probe = envs.make(cfg.env, **C.env_kwargs(cfg))
    agent = build_agent(cfg, probe.observation_space.shape, probe.action_space)
    probe.close()
    frames = np.random.default_rng(0).integers(
        0, 256, (cfg.num_envs, cfg.obs_size, cfg.obs_size, 3), dtype=np.uint8
    )
    full = jax.device_get(agent.policy_step(agent.state, agent.fixed, frames, agent.key, 3))
    ctx = mp.get_context("forkserver")
    cpus = sorted(os.sched_getaffinity(0))
    per = cfg.num_envs // n_actors
    for w in range(n_actors):
        q = ctx.Queue()
        share = cpus[w * len(cpus) // n_actors : max((w + 1) * len(cpus) // n_actors, 1)]
        p = ctx.Process(target=_padded_rows, args=(q, cfg, frames, w * per, per, share))
        p.start()
        part = q.get()
        p.join()
        rows = slice(w * per, (w + 1) * per)
        if not all(np.array_equal(f[rows], g) for f, g in zip(full, part, strict=True)):
            return False
    return True


def _padded_rows(q, cfg, frames, lo, per, cpus):
    os.sched_setaffinity(0, cpus)
    import jax

    from vrbfn_jax import envs
    from vrbfn_jax.train import build_agent

    probe = envs.make(cfg.env, **C.env_kwargs(cfg))
    agent = build_agent(cfg, probe.observation_space.shape, probe.action_space)
    probe.close()
    padded = np.zeros_like(frames)
    padded[lo : lo + per] = frames[lo : lo + per]
    out = jax.device_get(agent.policy_step(agent.state, agent.fixed, padded, agent.key, 3))
    q.put([o[lo : lo + per] for o in out])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=51_200, help="steps per run")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the three modes")
    ap.add_argument("--actors", type=int, default=2, help="actor processes (one per core here)")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    cfg = dataclasses.replace(C.defaults("vrbfn"), env="hgs", steps=args.steps, eval_episodes=0)
    if cfg.num_envs % args.actors:
        raise SystemExit(f"--actors {args.actors} must divide num_envs={cfg.num_envs}")
    runs = {"trainer": [], "actors": [], "actors_padded": []}
    for _ in range(args.rounds):
        rows, _, _ = bench_train._run(cfg)
        runs["trainer"].append(
            {
                "loop": sum(
                    cfg.num_envs * cfg.rollout_steps / float(r["steps_per_s"]) for r in rows
                ),
                "steps": len(rows) * cfg.num_envs * cfg.rollout_steps,
                "learn": sum(float(r["time_learn_s"]) for r in rows),
                "collect": sum(float(r["time_sim_s"]) + float(r["time_act_s"]) for r in rows),
            }
        )
        runs["actors"].append(_prototype(cfg, args.actors, False, args.steps))
        runs["actors_padded"].append(_prototype(cfg, args.actors, True, args.steps))
    bare = bench_envs._bare(cfg.env, 8000, cfg.num_envs, BARE_PROCESSES)
    total = lambda m, k: sum(r[k] for r in runs[m])
    sps = {m: total(m, "steps") / total(m, "loop") for m in runs}
    figures = {
        "settings": {
            "env": cfg.env,
            "method": cfg.method,
            "steps": args.steps,
            "num_envs": cfg.num_envs,
            "rollout_steps": cfg.rollout_steps,
            "actors": args.actors,
            "rounds": args.rounds,
        },
        "steps_per_s": {m: round(v, 1) for m, v in sps.items()},
        "to_trainer": {m: round(v / sps["trainer"], 3) for m, v in sps.items()},
        "ms_per_env_step": {
            m: {
                "collect": round(1e3 * total(m, "collect") / total(m, "steps"), 4),
                "learn": round(1e3 * total(m, "learn") / total(m, "steps"), 4),
            }
            for m in runs
        },
        # One actor's step: its num_envs / actors envs acted on, then stepped.
        "actor_step_ms": {
            m: {
                "act": round(1e3 * total(m, "act") / (total(m, "steps") / cfg.num_envs), 4),
                "sim": round(1e3 * total(m, "sim") / (total(m, "steps") / cfg.num_envs), 4),
            }
            for m in ("actors", "actors_padded")
        },
        "padded_rows_bit_identical": _padded_rows_equal(cfg, args.actors),
        "bare_engine_steps_per_s": round(bare, 1),
        "ratio_to_bare_engine": {m: round(v / bare, 3) for m, v in sps.items()},
        "target": "issue 11: ratio_to_bare_engine >= 0.30",
    }
    print(f"layouts on {cfg.env}, {cfg.num_envs} envs, {args.rounds} x {args.steps:,} steps each")
    for m, v in sps.items():
        ms = figures["ms_per_env_step"][m]
        print(
            f"  {m:<14} {v:7.0f} env-steps/s  x{figures['to_trainer'][m]:.3f}  "
            f"ratio to bare {figures['ratio_to_bare_engine'][m]:.3f}  "
            f"(collect {ms['collect']:.3f} ms, learn {ms['learn']:.3f} ms per env step)"
        )
    print(f"  bare engine    {bare:7.0f} env-steps/s")
    print(f"  padded rows bit-identical to the trainer's: {figures['padded_rows_bit_identical']}")
    path = write_result(
        "bench_layouts",
        figures,
        f"python -m experiments.bench_layouts --steps {args.steps} --rounds {args.rounds} "
        f"--actors {args.actors}",
        time.perf_counter() - t_start,
    )
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
