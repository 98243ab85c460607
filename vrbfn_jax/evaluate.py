"""Test episodes the paper's way: greedy actions (or sampled), on seeds never used in training.

Place in the data flow: a trained agent's jitted steps (``agent.Acting``), or uniform random
actions -> **test episodes** on their own envs -> the summary that ``eval.json`` holds. Each env
runs a fixed quota of episodes, so that short episodes are not over-counted (taking the first k
episodes to finish from N parallel envs would favour them). A finished run directory is
loaded here from its kept agent file, or from its last checkpoint (:func:`load_trained`), for
the studies and for :func:`reevaluate`; the host loop (``train``) evaluates the agent it has
just trained.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import agent as A
from vrbfn_jax import config as C
from vrbfn_jax import kept, lock, ppo, record, rundir
from vrbfn_jax.envs.vector import VectorEnv

# Training env seeds derive from SeedSequence([seed, 0, update]); evaluation's from this branch.
EVAL_BRANCH = 1


def summarise(episodes: list[dict], with_success: bool) -> dict:
    """Mean and std of each episode statistic. ``with_success`` (the PyBullet tasks) adds the
    success rate and the outcome, +1 for a success and -1 for a failure: the paper's Table 2
    kuka cells (CNN exactly -1, Auto -0.98 +- 0.15) fit that figure and not the per-step sum,
    whose failed episode is 200 x -0.02 = -4."""
    out = {"episodes": len(episodes)}
    for key in ("native_return", "return", "length"):
        vals = np.array([ep[key] for ep in episodes], np.float64)
        out[key] = {
            "mean": float(vals.mean()) if len(vals) else float("nan"),
            "std": float(vals.std()) if len(vals) else float("nan"),
        }
    if with_success:
        wins = np.array([ep.get("success", False) for ep in episodes], bool)
        out["success_rate"] = float(wins.mean()) if len(wins) else float("nan")
        outcome = np.where(wins, 1.0, -1.0)
        out["outcome"] = {
            "mean": float(outcome.mean()) if len(wins) else float("nan"),
            "std": float(outcome.std()) if len(wins) else float("nan"),
        }
    return out


def run_episodes(
    policy,
    env: str,
    seed: int,
    episodes: int,
    num_envs: int,
    num_workers: int,
    env_kwargs,
    pin: bool = True,
) -> list[dict]:
    """Runs ``episodes`` complete episodes with ``policy(frames uint8[N,...], t) -> actions[N]``.

    Returns the episodes' stats, ordered by env then by episode.
    """
    num_envs = max(1, min(num_envs, episodes))
    if num_workers and num_envs % num_workers:
        num_workers = 0
    quota = [episodes // num_envs + (i < episodes % num_envs) for i in range(num_envs)]
    done: list[list[dict]] = [[] for _ in range(num_envs)]
    with VectorEnv(
        env, num_envs, num_workers, seed=[seed, EVAL_BRANCH], env_kwargs=env_kwargs, pin=pin
    ) as venv:
        obs = venv.reset()
        t = 0
        while any(len(d) < q for d, q in zip(done, quota, strict=True)):
            obs, _, _, _, info = venv.step(np.asarray(policy(obs, t)))  # the actions to the host
            t += 1
            for i, ep in info["episodes"]:
                if len(done[i]) < quota[i]:
                    done[i].append(ep)
    return [ep for d in done for ep in d]


def test_episodes(plan, policy, name: str) -> dict:
    """``plan.cfg.eval_episodes`` test episodes of ``policy(frames, t) -> actions`` on the
    plan's envs: eval.json's summary, ``name`` its policy."""
    cfg = plan.cfg
    t0 = time.perf_counter()
    episodes = run_episodes(
        policy,
        cfg.env,
        cfg.seed,
        cfg.eval_episodes,
        cfg.num_envs,
        plan.num_workers,
        plan.env_kwargs,
        pin=cfg.pin_cpus,
    )
    return {
        "policy": name,
        "seeds": f"SeedSequence([{cfg.seed}, {EVAL_BRANCH}]) (training: [seed, 0, u])",
        **summarise(episodes, with_success=cfg.env in ("loc", "reach")),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def run_eval(plan, acting, state: ppo.TrainState, fixed, key, see=None) -> dict:
    """Test episodes of a trained agent (``acting``: its jitted steps), greedy or sampled as
    ``plan.cfg.eval_policy``, on the plan's envs (a study may resolve other renderings).

    ``see(frames uint8[N, H, W, C], t) -> uint8[N, H, W, C]``, if given, is what the agent sees
    instead of each frame (the studies' corrupted observations)."""
    k_eval = jax.random.fold_in(key, 2)
    state = acting.prepare(state)  # what acting reads, as in training's rollouts
    if plan.cfg.eval_policy == "greedy":
        act = lambda frames, t: acting.greedy_step(state, fixed, frames)
    else:
        act = lambda frames, t: acting.sample_step(state, fixed, frames, k_eval, jnp.int32(t))
    policy = act if see is None else (lambda frames, t: act(see(frames, t), t))
    return test_episodes(plan, policy, plan.cfg.eval_policy)


def random_policy(action_space, seed: int):
    """Uniform random actions over ``action_space``, from their own seed branch:
    ``policy(frames[N, ...], t) -> actions[N]``."""
    import gymnasium as gym

    rng = np.random.default_rng(np.random.SeedSequence([seed, EVAL_BRANCH, 1]))
    if isinstance(action_space, gym.spaces.Discrete):
        return lambda frames, t: rng.integers(0, action_space.n, len(frames))
    low, high = action_space.low, action_space.high
    return lambda frames, t: rng.uniform(low, high, (len(frames), *low.shape)).astype(low.dtype)


def format_eval(ev: dict) -> str:
    """An evaluation's summary as one line."""
    n, r = ev["native_return"], ev["return"]
    text = (
        f"{ev['episodes']} {ev['policy']} episodes: native return {n['mean']:.3f} +- "
        f"{n['std']:.3f}, paper return {r['mean']:.3f} +- {r['std']:.3f}, "
        f"length {ev['length']['mean']:.1f}"
    )
    if "success_rate" in ev:
        o = ev["outcome"]
        text += f", success {ev['success_rate']:.1%} (outcome {o['mean']:.2f} +- {o['std']:.2f})"
    return text


# ----------------------------------------------------------------------------------------------
# A trained run directory: restored from its last checkpoint, evaluated again


def upgrade_checkpoint(raw: dict) -> dict:
    """A run's checkpoint (``{"state", "fixed", "key"}``) of an older layout, in this one's
    names (``rundir.Checkpoints.restore``)."""
    return {**raw, "state": ppo.upgrade_layout(raw["state"])}


# What eval.json holds beside the test episodes' summary: how it was made.
MADE = ("record", "train_wall_s")


def read_eval(path: Path, name: str = "eval.json") -> dict | None:
    """An evaluation's summary of its test episodes (as :func:`run_eval` returns it, without
    its record), or None if ``path`` has no such file."""
    data = rundir.read_json(path / name)
    return None if data is None else {k: v for k, v in data.items() if k not in MADE}


class Trained(NamedTuple):
    """A fully trained run, restored: its plan, agent and the last checkpoint's contents."""

    path: Path
    plan: C.Plan
    agent: A.Agent
    state: ppo.TrainState
    fixed: dict
    key: jax.Array


def hold_trained(cfg: C.TrainConfig, log=print):
    """The lock of ``cfg``'s run directory, for a command that evaluates or studies it."""
    return lock.hold(rundir.run_path(C.validate(cfg)), cfg.break_lock, log)


def load_trained(cfg: C.TrainConfig, from_checkpoint: bool = False) -> Trained:
    """The fully trained run of ``cfg``: its kept agent (``agent.safetensors``, which needs
    nothing else of the run but ``config.json``), else its last checkpoint (a run trained
    before agents were kept; ``from_checkpoint``: that one even where a kept agent is there).
    A missing, different or unfinished run, or one with neither, is a ConfigError."""
    plan = C.resolve(cfg)
    cfg = plan.cfg
    path = rundir.run_path(cfg)
    diffs = rundir.compare(path, C.to_dict(cfg))
    if diffs is None:
        raise C.ConfigError(f"no run in {path}; train it first with experiments.train")
    if diffs:
        raise C.ConfigError(f"{path} holds a different config ({'; '.join(diffs)})")
    if cfg.method == "random":
        raise C.ConfigError("METHOD=random has no trained agent to evaluate or study")
    if not from_checkpoint and (path / kept.FILE).exists():
        try:
            agent = kept.read(path, plan)
        except kept.KeptError as err:
            raise C.ConfigError(str(err)) from None
        return Trained(path, plan, agent, agent.state, agent.fixed, agent.key)
    if not (path / "checkpoints").is_dir():
        raise C.ConfigError(
            f"{path} has neither {kept.FILE} (the kept agent) nor checkpoints/: no agent to act "
            f"with; copy its {kept.FILE} there, or train it again with experiments.train"
        )
    agent = A.build(plan)
    ckpt = rundir.Checkpoints(path)
    try:
        latest = ckpt.latest()
        if latest != plan.num_updates:
            raise C.ConfigError(f"{path} is not fully trained (last checkpoint: {latest})")
        like = {"state": agent.state, "fixed": agent.fixed, "key": agent.key}
        tree, _ = ckpt.restore(latest, like, upgrade_checkpoint)
    finally:
        ckpt.close()
    return Trained(path, plan, agent, tree["state"], tree["fixed"], tree["key"])


def reevaluate(cfg: C.TrainConfig, log=print) -> tuple[Path, dict]:
    """Test episodes of a fully trained run with ``cfg.eval_policy`` and ``cfg.eval_episodes``,
    from its last checkpoint, written to ``eval_<policy>.json`` beside its ``eval.json``."""
    stamp = record.begin()
    with hold_trained(cfg, log):
        run = load_trained(cfg)
        path = run.path
        log(f"evaluating {path}: {cfg.eval_episodes} episodes, {cfg.eval_policy} policy ...")
        ev = run_eval(run.plan, run.agent.acting, run.state, run.fixed, run.key)
        out = record.write_json(path / f"eval_{cfg.eval_policy}.json", ev, stamp)
    log(f"eval: {format_eval(ev)}\nwrote {out}")
    return out, ev


def keep_from_checkpoint(cfg: C.TrainConfig, log=print) -> Path:
    """Writes ``agent.safetensors`` for a run trained before agents were kept, from its last
    checkpoint (a run trained now writes its own at the end of training)."""
    stamp = record.begin()
    with hold_trained(cfg, log):
        run = load_trained(cfg, from_checkpoint=True)
        out = kept.write(run.path, run.plan, run.agent.method, run.state, run.fixed, stamp)
    log(f"wrote {out} ({out.stat().st_size:,} bytes)")
    return out


def episode_differences(a: dict, b: dict) -> list[str]:
    """The fields where two evaluations' summaries differ, but for their wall time."""
    return sorted(k for k in {*a, *b} - {"wall_s"} if a.get(k) != b.get(k))


def verify_kept(cfg: C.TrainConfig, log=print) -> list[str]:
    """Runs a run's test episodes again from its kept agent alone, with each policy that it has
    an evaluation of (``eval.json``, ``eval_sample.json``), and returns what differs from those
    (nothing: the kept agent is the trained one, on this machine type)."""
    out = []
    with hold_trained(cfg, log):
        run = load_trained(cfg)
        for name, policy in (("eval.json", None), ("eval_sample.json", "sample")):
            saved = read_eval(run.path, name)
            if saved is None:
                continue
            policy = policy or saved["policy"]
            again = dataclasses.replace(
                cfg, eval_policy=policy, eval_episodes=int(saved["episodes"])
            )
            plan = C.resolve(again)
            ev = run_eval(plan, run.agent.acting, run.state, run.fixed, run.key)
            diffs = episode_differences(saved, ev)
            verdict = "differs in " + ", ".join(diffs) if diffs else "the same"
            log(f"{run.path / name}: {verdict}")
            out += [f"{name}: {d}" for d in diffs]
    return out
