"""The training host loop: envs -> bridge -> extract -> act -> buffer -> PPO update, repeated.

One call of :func:`train` runs (or resumes, or reports) one run directory. Per env step: one
jitted ``policy_step`` (extraction and acting together) and one vector-env step. Per rollout:
one jitted ``update``. Everything random derives from ``cfg.seed``:

- ``jax.random.key(seed)`` splits into the extractor's key, the heads' init key and the loop key;
  the loop key gives each env step's action key by ``fold_in(step)`` and each update's key by
  ``fold_in(update)``, so a resumed run needs only the loop key and the counters;
- env seeds derive from ``SeedSequence([seed, 0, u])``, where u is the update at which the envs
  were last reset. Envs are reset at every checkpoint, so a run resumed from a checkpoint replays
  the uninterrupted run bit for bit on CPU. (Episodes in flight at a checkpoint are cut there,
  like a time limit; they bootstrap and are not counted in the returns.)
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import bridge, evaluate, ppo, rundir
from vrbfn_jax import config as C
from vrbfn_jax import networks as nets
from vrbfn_jax.envs.vector import VectorEnv
from vrbfn_jax.methods import make_encoder


class Outcome(NamedTuple):
    status: str  # "finished", "already_done", "interrupted" or "nonfinite"
    path: Path
    eval: dict | None


class _Interrupt:
    """First Ctrl-C: finish the current update, checkpoint and stop. Second: stop at once."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: no handler, Ctrl-C behaves as usual
            self._previous = None
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _build(cfg: C.TrainConfig, obs_shape, action_space):
    encoder = make_encoder(cfg.method, cfg.vrbfn)
    spec = nets.ActionSpec.of(action_space)
    learner = ppo.make_learner(cfg.ppo, spec, C.num_updates(cfg))
    k_enc, k_init, k_loop = jax.random.split(jax.random.key(cfg.seed), 3)
    fixed = encoder.init(k_enc, obs_shape)
    state = learner.init(k_init, (encoder.feature_dim(fixed),))

    @jax.jit
    def policy_step(state, fixed, frames, key, step):
        feats = encoder.features(fixed, frames)
        action, log_prob, value = learner.act(state, feats, jax.random.fold_in(key, step))
        return action, log_prob, value, feats

    @jax.jit
    def value_of(state, fixed, frames):
        return learner.value(state, encoder.features(fixed, frames))

    @jax.jit
    def greedy_step(state, fixed, frames):
        return learner.act_greedy(state, encoder.features(fixed, frames))

    return encoder, learner, fixed, state, k_loop, policy_step, value_of, greedy_step


def _inject_fault(update: int) -> None:
    """Fault injection for the tests, after update N: ``VRBFN_FAULT=kill@N`` (SIGKILL to the
    trainer), ``sigint@N`` (SIGINT to the trainer), ``groupint@N`` (SIGINT to its whole process
    group, as a terminal's Ctrl-C) or ``simkill@N`` (SIGKILL to one ViZDoom simulator)."""
    spec = os.environ.get("VRBFN_FAULT")
    if not spec:
        return
    kind, at = spec.split("@")
    if int(at) != update:
        return
    if kind == "simkill":
        import psutil  # a dev dependency, needed only here

        sims = [p for p in psutil.Process().children(recursive=True) if "vizdoom" in p.name()]
        sims[0].kill()
        psutil.wait_procs(sims[:1], timeout=5)
    elif kind == "groupint":
        os.killpg(os.getpgrp(), signal.SIGINT)
    else:
        os.kill(os.getpid(), signal.SIGKILL if kind == "kill" else signal.SIGINT)


def _env_seed(cfg: C.TrainConfig, update: int) -> list[int]:
    return [cfg.seed, 0, update]


def _mean(xs):
    return float(np.mean(xs)) if xs else float("nan")


def _plot_curve(path: Path, rows: list[dict], env: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([float(r["env_steps"]) for r in rows])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, key, label in (
        (axes[0], "return_mean", "episodic return (paper reward)"),
        (axes[1], "native_return_mean", "episodic return (native)"),
    ):
        vals = np.array([float(r[key]) if r[key] not in ("", "nan") else np.nan for r in rows])
        ax.plot(steps, vals, lw=0.6, alpha=0.35, label="per update")
        k = max(1, len(vals) // 50)  # a running mean over 2% of the run
        ok = np.isfinite(vals)
        if ok.sum() > k:
            smooth = np.convolve(vals[ok], np.ones(k) / k, mode="valid")
            ax.plot(steps[ok][k - 1 :], smooth, lw=1.5, label=f"mean of {k} updates")
        ax.legend(fontsize=8)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{env}: VRBFN + PPO, training")
    fig.tight_layout()
    fig.savefig(path / "curve.png", dpi=110)
    plt.close(fig)


def _format_eval(ev: dict) -> str:
    n, r = ev["native_return"], ev["return"]
    text = (
        f"{ev['episodes']} {ev['policy']} episodes: native return {n['mean']:.3f} +- "
        f"{n['std']:.3f}, paper return {r['mean']:.3f} +- {r['std']:.3f}, "
        f"length {ev['length']['mean']:.1f}"
    )
    if "success_rate" in ev:
        text += f", success {ev['success_rate']:.1%}"
    return text


def run_eval(cfg, state, fixed, k_loop, greedy_step, policy_step) -> dict:
    """EVAL_EPISODES test episodes with the trained policy: the summary for eval.json."""
    k_eval = jax.random.fold_in(k_loop, 2)
    if cfg.eval_policy == "greedy":
        policy = lambda frames, t: greedy_step(state, fixed, bridge.to_device(frames))
    else:
        policy = lambda frames, t: policy_step(
            state, fixed, bridge.to_device(frames), k_eval, jnp.int32(t)
        )[0]
    t0 = time.perf_counter()
    episodes = evaluate.run_episodes(
        policy,
        cfg.env,
        cfg.seed,
        cfg.eval_episodes,
        cfg.num_envs,
        C.num_workers(cfg),
        C.env_kwargs(cfg),
    )
    ev = {
        "policy": cfg.eval_policy,
        "seeds": f"SeedSequence([{cfg.seed}, {evaluate.EVAL_BRANCH}]) (training: [seed, 0, u])",
        **evaluate.summarise(episodes, with_success=cfg.env in ("loc", "reach")),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    return ev


def train(cfg: C.TrainConfig, log=print, progress: bool | None = None) -> Outcome:
    """Trains, resumes or reports the run directory of ``cfg``. See the module docstring."""
    cfg = C.validate(cfg)
    path = rundir.run_path(cfg)
    saved = rundir.read_config(path)
    if saved is not None:
        diffs = C.differences(saved, C.to_dict(cfg))
        if diffs and not cfg.overwrite:
            raise C.ConfigError(
                f"{path} holds a run with a different config ({'; '.join(diffs)}); "
                "pass --overwrite to replace it, or choose another --runs or --seed"
            )
        if diffs:
            log(f"--overwrite: removing {path}")
            shutil.rmtree(path)
        elif (path / "eval.json").exists():
            ev = json.loads((path / "eval.json").read_text())
            log(f"{path} is already trained and evaluated; not retraining.")
            log(f"eval: {_format_eval(ev)}")
            return Outcome("already_done", path, ev)
    rundir.write_config(path, cfg)

    env_kwargs = C.env_kwargs(cfg)
    probe = VectorEnv(cfg.env, 1, 0, seed=0, env_kwargs=env_kwargs)
    obs_space, act_space = probe.single_observation_space, probe.single_action_space
    probe.close()
    encoder, learner, fixed, state, k_loop, policy_step, value_of, greedy_step = _build(
        cfg, obs_space.shape, act_space
    )
    n_actor = nets.param_count(state.actor_params)
    n_critic = nets.param_count(state.critic_params)
    log(
        f"{cfg.env} / {cfg.method} / seed {cfg.seed}: {encoder.feature_dim(fixed)} features; "
        f"trainable params: actor {n_actor:,} + critic {n_critic:,} = {n_actor + n_critic:,} "
        "(paper, VRBFN: 257k)"
    )

    ckpt = rundir.Checkpoints(path)
    start, meta = 0, {"episodes": 0, "restarts": 0}
    latest = ckpt.latest()
    if latest is not None:
        tree, meta = ckpt.restore(latest, {"state": state, "fixed": fixed, "key": k_loop})
        state, fixed, k_loop = tree["state"], tree["fixed"], tree["key"]
        start = int(meta["update"])
        log(f"resuming from the checkpoint at update {start} ({int(state.env_steps):,} steps)")

    total = C.num_updates(cfg)
    n, t_len = cfg.num_envs, cfg.rollout_steps
    batch_steps = n * t_len
    status = "finished"
    if start < total:
        ctx = {
            "learner": learner,
            "state": state,
            "fixed": fixed,
            "k_loop": k_loop,
            "policy_step": policy_step,
            "value_of": value_of,
            "ckpt": ckpt,
            "path": path,
            "start": start,
            "meta": meta,
            "total": total,
            "batch_steps": batch_steps,
            "feature_dim": encoder.feature_dim(fixed),
            "env_kwargs": env_kwargs,
        }
        status = _loop(cfg, ctx, log, progress)
        state = ctx["state"]
    ckpt.close()
    if status != "finished":
        return Outcome(status, path, None)

    _plot_curve(path, rundir.read_metrics(path), cfg.env)
    ev = None
    if cfg.eval_episodes:
        log(f"evaluating: {cfg.eval_episodes} episodes, {cfg.eval_policy} policy ...")
        ev = run_eval(cfg, state, fixed, k_loop, greedy_step, policy_step)
        log(f"eval: {_format_eval(ev)}")
    (path / "eval.json").write_text(json.dumps(ev or {"episodes": 0}, indent=2) + "\n")
    log(f"done: {path}")
    return Outcome("finished", path, ev)


def _loop(cfg, ctx: dict, log, progress) -> str:
    """Updates from ``ctx['start']`` to ``ctx['total']``. Returns the run's status."""
    learner, fixed, k_loop = ctx["learner"], ctx["fixed"], ctx["k_loop"]
    policy_step, value_of, ckpt = ctx["policy_step"], ctx["value_of"], ctx["ckpt"]
    state, start, total, meta = ctx["state"], ctx["start"], ctx["total"], ctx["meta"]
    n, t_len = cfg.num_envs, cfg.rollout_steps
    k_act, k_upd = jax.random.fold_in(k_loop, 0), jax.random.fold_in(k_loop, 1)
    buf = bridge.RolloutBuffer(t_len, n, ctx["feature_dim"])
    episodes_total = int(meta["episodes"])
    restarts_before = int(meta["restarts"])
    metrics_log = rundir.MetricsLog(ctx["path"], start)
    use_bar = sys.stderr.isatty() if progress is None else progress
    bar = None
    if use_bar:
        from tqdm import tqdm

        bar = tqdm(
            total=total * ctx["batch_steps"],
            initial=start * ctx["batch_steps"],
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
        )
    log_every = max(1, total // 20)

    venv = VectorEnv(
        cfg.env, n, C.num_workers(cfg), seed=_env_seed(cfg, start), env_kwargs=ctx["env_kwargs"]
    )
    status = "finished"

    def save(update):
        ckpt.save(
            update,
            {"state": state, "fixed": fixed, "key": k_loop},
            {
                "update": update,
                "episodes": episodes_total,
                "restarts": restarts_before + venv.restarts,
            },
        )

    try:
        with _Interrupt() as interrupt:
            obs = venv.reset()
            for u in range(start, total):
                t_row = time.perf_counter()
                t_sim = t_act = 0.0
                rets, natives, lengths = [], [], []
                for t in range(t_len):
                    step = u * t_len + t
                    t0 = time.perf_counter()
                    # One host transfer for the four outputs, not four synchronising ones.
                    action, logp, value, feats = jax.device_get(
                        policy_step(state, fixed, bridge.to_device(obs), k_act, np.int32(step))
                    )
                    t1 = time.perf_counter()
                    next_obs, reward, term, trunc, info = venv.step(action)
                    t2 = time.perf_counter()
                    buf.add(t, feats, action, logp, value, reward, term, trunc)
                    if trunc.any():
                        buf.final_values[t] = np.asarray(
                            value_of(state, fixed, bridge.to_device(info["final_obs"]))
                        )
                    for _, ep in info["episodes"]:
                        rets.append(ep["return"])
                        natives.append(ep["native_return"])
                        lengths.append(ep["length"])
                    obs = next_obs
                    t_act += t1 - t0 + (time.perf_counter() - t2)
                    t_sim += t2 - t1
                t0 = time.perf_counter()
                batch = buf.finish(np.asarray(value_of(state, fixed, bridge.to_device(obs))))
                new_state, m = learner.update(state, batch, jax.random.fold_in(k_upd, u))
                m = jax.device_get(m)
                t_learn = time.perf_counter() - t0
                if m["nonfinite"]:
                    log(
                        f"error: non-finite loss at update {u + 1}; stopping. The last good "
                        f"checkpoint (update {ckpt.latest()}) is kept in {ckpt.dir}."
                    )
                    return "nonfinite"
                state = ctx["state"] = new_state
                episodes_total += len(rets)
                done = u + 1
                wall = time.perf_counter() - t_row
                row = {
                    "update": done,
                    "env_steps": int(state.env_steps),
                    "episodes": episodes_total,
                    "return_mean": _mean(rets),
                    "native_return_mean": _mean(natives),
                    "length_mean": _mean(lengths),
                    **{k: float(v) for k, v in m.items()},
                    "steps_per_s": n * t_len / wall,
                    "time_sim_s": t_sim,
                    "time_act_s": t_act,
                    "time_learn_s": t_learn,
                    "restarts": restarts_before + venv.restarts,
                }
                metrics_log.write(row)
                if bar is not None:
                    bar.update(n * t_len)
                    bar.set_postfix(
                        ret=f"{row['return_mean']:.3f}",
                        native=f"{row['native_return_mean']:.1f}",
                        refresh=False,
                    )
                elif done % log_every == 0 or done == total:
                    log(
                        f"update {done}/{total}  steps {row['env_steps']:,}  "
                        f"return {row['return_mean']:.3f}  native {row['native_return_mean']:.2f}  "
                        f"{row['steps_per_s']:.0f} steps/s  restarts {row['restarts']}"
                    )
                if done % cfg.checkpoint_every == 0 or done == total:
                    save(done)
                    if done < total:
                        obs = venv.reset(seed=_env_seed(cfg, done))
                _inject_fault(done)
                if interrupt.requested and done < total:
                    if ckpt.latest() != done:
                        save(done)
                    log(
                        f"interrupted: checkpoint saved at update {done}. Run the same command "
                        "again to resume."
                    )
                    return "interrupted"
    finally:
        if bar is not None:
            bar.close()
        metrics_log.close()
        venv.close()
    return status
