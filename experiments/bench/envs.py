"""Benchmark of the five envs: alone, through the vector env, and against a bare DoomGame loop.

The bare loop (ViZDoom's engine with the env's settings, ``doom.new_game``, and random actions,
in the same number of processes, no resize) is the physical limit of this machine; it is timed
in the same run.
ViZDoom envs are also timed in-process (``num_workers=0``, stepped from threads), as the trainer
runs them: with the threads and their engines pinned to the CPUs (the default) and unpinned,
alternated: what pinning gives.
The PyBullet envs are timed with the layered renderer (``fast_render``, the default) and with
the physics client drawn directly, alternated in the same run, and one env's step is split into
rendering and the rest.
Writes ``results/bench_envs.json``.

    python -m experiments.bench.envs [--steps 4000] [--bullet-steps 8000] [--envs 8] [--workers 2]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import time

import numpy as np

from experiments.bench.common import RESULTS, write_result
from vrbfn_jax import envs
from vrbfn_jax.envs.doom import SCENARIOS, TIME_LIMIT_TICS, new_game
from vrbfn_jax.envs.vector import VectorEnv

NAMES = ["dtc", "hgs", "mwh", "loc", "reach"]


def _single(name, steps):
    env = envs.make(name)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_act = env.action_space.n
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, te, tr, _ = env.step(int(rng.integers(n_act)))
        if te or tr:
            env.reset()
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt


def _vector(name, steps, n, workers, pin=True):
    with VectorEnv(name, n, num_workers=workers, seed=0, pin=pin) as venv:
        venv.reset()
        rng = np.random.default_rng(0)
        n_act = venv.single_action_space.n
        t0 = time.perf_counter()
        for _ in range(steps // n):
            venv.step(rng.integers(0, n_act, n))
        return (steps // n) * n / (time.perf_counter() - t0)


def _bare_worker(scenario, games, steps, out):
    sc = SCENARIOS[scenario]
    pool = []
    for g in range(games):
        game = new_game(sc)  # the env's own engine settings, HUD included
        game.set_seed(g)
        game.new_episode()
        pool.append(game)
    k = len(sc.buttons)
    acts = [[0] * k] + [[int(i == j) for i in range(k)] for j in range(k)]
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for _ in range(steps // games):
        for game in pool:
            game.make_action(acts[rng.integers(len(acts))], 4)
            if game.is_episode_finished() or game.get_episode_time() >= TIME_LIMIT_TICS:
                game.new_episode()
            else:
                game.get_state().screen_buffer  # noqa: B018 - read the frame, as an agent would
    out.put(((steps // games) * games, time.perf_counter() - t0))
    for game in pool:
        game.close()


def _bare(scenario, steps, n, workers):
    ctx = mp.get_context("forkserver")
    q = ctx.Queue()
    procs = [
        ctx.Process(target=_bare_worker, args=(scenario, n // workers, steps // workers, q))
        for _ in range(workers)
    ]
    for p in procs:
        p.start()
    res = [q.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(s / dt for s, dt in res)


def _bullet_split(name, steps, fast_render):
    """ms per step of one PyBullet env, split into rendering and the rest (physics, reward)."""
    env = envs.make(name, fast_render=fast_render)
    u = env.unwrapped
    env.reset(seed=0)
    spent = [0.0]
    draw = u._render

    def timed_render(*a):
        t0 = time.perf_counter()
        out = draw(*a)
        spent[0] += time.perf_counter() - t0
        return out

    u._render = timed_render
    rng = np.random.default_rng(0)
    spent[0] = 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, te, tr, _ = env.step(int(rng.integers(env.action_space.n)))
        if te or tr:
            env.reset()
    total = time.perf_counter() - t0
    env.close()
    return {"render_ms": 1e3 * spent[0] / steps, "other_ms": 1e3 * (total - spent[0]) / steps}


def _bullet_render(name, steps, n, workers):
    """The layered renderer (the default) against drawing the physics client, alternated."""
    out = {}
    for label, fast in (("full", False), ("fast", True), ("full_2", False), ("fast_2", True)):
        with VectorEnv(
            name, n, num_workers=workers, seed=0, env_kwargs={"fast_render": fast}
        ) as venv:
            venv.reset()
            rng = np.random.default_rng(0)
            t0 = time.perf_counter()
            for _ in range(steps // n):
                venv.step(rng.integers(0, venv.single_action_space.n, n))
            out[label] = (steps // n) * n / (time.perf_counter() - t0)
    row = {
        "vector_full_render": (out["full"] + out["full_2"]) / 2,
        "vector_fast_render": (out["fast"] + out["fast_2"]) / 2,
    }
    row["fast_to_full"] = row["vector_fast_render"] / row["vector_full_render"]
    for label, fast in (("full", False), ("fast", True)):
        for k, v in _bullet_split(name, steps // 2, fast).items():
            row[f"{label}_{k}"] = v
    return row


def side_by_side(path, seed=0):
    """A picture of the same states drawn both ways (loc: random actions; reach: random
    actions, then joint angles that put the gripper above the cube), and their difference."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pybullet as pb

    rng = np.random.default_rng(seed)
    shots = []
    for name in ("loc", "reach"):
        pair = [envs.make(name, fast_render=f) for f in (False, True)]
        for e in pair:
            e.reset(seed=seed)
        for k in range(3):
            for _ in range(5):
                a = int(rng.integers(pair[0].action_space.n))
                for e in pair:
                    e.step(a)
            if name == "reach" and k > 0:
                u = pair[0].unwrapped
                target = u._cube_pos + rng.uniform([-0.1, -0.1, 0.05], [0.1, 0.1, 0.25])
                q = pb.calculateInverseKinematics(
                    u._kuka, u._tips[0], target.tolist(), physicsClientId=u._client
                )
                for e in pair:
                    w = e.unwrapped
                    for j, v in zip(w._joints, q, strict=True):
                        pb.resetJointState(w._kuka, j, v, physicsClientId=w._client)
                    w._observe()
            shots.append((name, pair[0].render(), pair[1].render()))
        for e in pair:
            e.close()
    fig, axes = plt.subplots(3, len(shots), figsize=(2 * len(shots), 6.4))
    for col, (name, full, fast) in enumerate(shots):
        diff = np.abs(full.astype(int) - fast.astype(int)).max(-1)
        for row, (img, title) in enumerate(
            ((full, f"{name}: full"), (fast, f"{name}: fast"), (diff, f"|diff| max {diff.max()}"))
        ):
            ax = axes[row, col]
            ax.imshow(img, vmin=0, vmax=255, cmap="gray" if row == 2 else None)
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    fig.suptitle("PyBullet frames: the physics client drawn (full) and the layered renderer (fast)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=4000, help="steps per ViZDoom measurement")
    ap.add_argument(
        "--bullet-steps",
        type=int,
        default=8000,
        help="steps per PyBullet measurement: enough to warm the scenery cache, as training does",
    )
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    os.chdir(tempfile.mkdtemp())  # vizdoom writes _vizdoom.ini into the working directory
    rows = {}
    for name in NAMES:
        steps = args.steps if name in SCENARIOS else args.bullet_steps
        row = {
            "single": _single(name, steps),
            "vector": _vector(name, steps, args.envs, args.workers),
        }
        if name in SCENARIOS:
            # What the trainer uses for ViZDoom: in-process, stepped at once from threads, each
            # thread pinned with its engines to a CPU; against the unpinned mode, alternated.
            runs = {True: [], False: []}
            for pin in (True, False, True, False):
                runs[pin].append(_vector(name, steps, args.envs, 0, pin=pin))
            row["in_process"] = float(np.mean(runs[True]))
            row["in_process_unpinned"] = float(np.mean(runs[False]))
            row["pinned_to_unpinned"] = row["in_process"] / row["in_process_unpinned"]
            row["bare"] = _bare(name, steps, args.envs, args.workers)
            row["vector_to_bare"] = row["vector"] / row["bare"]
            row["in_process_to_bare"] = row["in_process"] / row["bare"]
        else:
            row.update(_bullet_render(name, steps, args.envs, args.workers))
        rows[name] = {
            k: round(v, 3 if k.endswith(("_to_bare", "_to_full", "_ms", "_to_unpinned")) else 1)
            for k, v in row.items()
        }
    figures = {
        "settings": {
            "envs": args.envs,
            "workers": args.workers,
            "obs": "64x64x3",
            "frame_skip": 4,
            "render": "160x120",
        },
        "steps_per_s": rows,
        "target": "vector >= 0.8 x bare (ViZDoom); fast_to_full >= 3 (reach), >= 2 (loc)",
    }
    print(
        f"env-steps/s, random actions; vector = {args.envs} envs in {args.workers} workers, "
        f"in-process = {args.envs} envs stepped from threads in this process"
    )
    head = f"  {'env':<7}{'single':>9}{'vector':>9}{'in-proc':>9}{'unpinned':>9}{'bare':>9}"
    print(head + f"{'vec/bare':>10}{'in-proc/bare':>14}{'pinned/unpinned':>17}")
    for name, r in rows.items():
        line = f"  {name:<7}{r['single']:>9.0f}{r['vector']:>9.0f}"
        if "bare" in r:
            line += f"{r['in_process']:>9.0f}{r['in_process_unpinned']:>9.0f}{r['bare']:>9.0f}"
            line += f"{r['vector_to_bare']:>10.2f}{r['in_process_to_bare']:>14.2f}"
            line += f"{r['pinned_to_unpinned']:>17.2f}"
        print(line)
    for name in ("loc", "reach"):
        r = rows[name]
        print(
            f"  {name}: vector env {r['vector_full_render']:.0f} -> {r['vector_fast_render']:.0f}"
            f" env-steps/s with the layered renderer (x{r['fast_to_full']:.2f}); one env, ms"
            f" per step: render {r['full_render_ms']:.2f} -> {r['fast_render_ms']:.2f}, physics"
            f" and the rest {r['full_other_ms']:.2f} -> {r['fast_other_ms']:.2f}"
        )
    print(f"  wrote {side_by_side(RESULTS / 'bullet_fast_render.png')}")
    path = write_result("bench_envs", figures, "python -m experiments.bench.envs")
    print(f"  wrote {path}")
    return figures


if __name__ == "__main__":
    main()
