"""The training host loop: a rollout (envs -> extract -> act -> buffer) -> PPO update, repeated.

One call of :func:`train` runs (or resumes, or reports) one run directory. Per rollout,
:mod:`vrbfn_jax.rollout` runs one jitted ``policy_step`` (extraction and acting together) and
one vector-env step per env step, in this process or in actor processes (``cfg.actors``); then
one jitted ``update`` runs here. Everything random derives from ``cfg.seed``:

- ``jax.random.key(seed)`` splits into the extractor's key, the heads' init key and the loop key;
  the loop key gives each env step's action key by ``fold_in(step)`` and each update's key by
  ``fold_in(update)``, so a resumed run needs only the loop key and the counters;
- env seeds derive from ``SeedSequence([seed, 0, u])``, where u is the update at which the envs
  were last reset. Envs are reset at every checkpoint, so a run resumed from a checkpoint replays
  the uninterrupted run bit for bit on CPU. (Episodes in flight at a checkpoint are cut there,
  like a time limit; they bootstrap and are not counted in the returns.)
"""

from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vrbfn_jax import config as C
from vrbfn_jax import evaluate, lock, methods, ppo, record, rollout, rundir
from vrbfn_jax import networks as nets
from vrbfn_jax.envs.vector import VectorEnv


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


class Agent(NamedTuple):
    """One run's agent, built from its config: the method, the learner and their jitted steps.

    Attributes:
      method: the :class:`~vrbfn_jax.methods.Method` (what the buffer holds, what trains).
      learner: PPO's pure functions.
      fixed: the frozen extractor's params (``{}`` for a trainable method).
      state: the initial :class:`~vrbfn_jax.ppo.TrainState`.
      key: the loop key (actions, updates, evaluation).
      inputs: shape and dtype of what the buffer holds per env step (features or frames).
      policy_step: ``(state, fixed, frames, key, step) -> (action, log_prob, value, inputs)``.
      value_of: ``(state, fixed, frames) -> value``.
      greedy_step: ``(state, fixed, frames) -> action``.
      heads_input: ``(state, fixed, frames) -> f32[B, F]``, what the heads read (the studies).
    """

    method: methods.Method
    learner: ppo.Learner
    fixed: dict
    state: ppo.TrainState
    key: jax.Array
    inputs: jax.ShapeDtypeStruct
    policy_step: Callable
    value_of: Callable
    greedy_step: Callable
    heads_input: Callable


def agent_keys(seed: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The extractor's, the heads' init and the loop key of PPO seed ``seed``."""
    k_enc, k_init, k_loop = jax.random.split(jax.random.key(seed), 3)
    return k_enc, k_init, k_loop


def _learner(cfg: C.TrainConfig, method: methods.Method, action_space) -> ppo.Learner:
    spec = nets.ActionSpec.of(action_space)
    return ppo.make_learner(
        cfg.ppo, spec, C.num_updates(cfg), trunk=method.trunk, aux_coef=method.aux_coef
    )


def _acting(method: methods.Method, learner: ppo.Learner) -> tuple[Callable, Callable]:
    """The jitted ``policy_step`` and ``value_of`` of :class:`Agent`."""

    @jax.jit
    def policy_step(state, fixed, frames, key, step):
        x = method.features(fixed, frames)
        action, log_prob, value = learner.act(state, x, jax.random.fold_in(key, step))
        return action, log_prob, value, x

    @jax.jit
    def value_of(state, fixed, frames):
        return learner.value(state, method.features(fixed, frames))

    return policy_step, value_of


def acting_steps(cfg: C.TrainConfig, fixed, obs_shape, action_space):
    """What an actor process needs to act (``rollout.ActorActing``): ``(inputs, policy_step,
    value_of)`` as in :class:`Agent`, without initialising the heads or the extractor."""
    method = methods.make_method(cfg)
    policy_step, value_of = _acting(method, _learner(cfg, method, action_space))
    return methods.input_spec(method, fixed, obs_shape), policy_step, value_of


def build_agent(cfg: C.TrainConfig, obs_shape, action_space) -> Agent:
    method = methods.make_method(cfg)
    learner = _learner(cfg, method, action_space)
    k_enc, k_init, k_loop = agent_keys(cfg.seed)
    fixed = method.init(k_enc, obs_shape)
    inputs = methods.input_spec(method, fixed, obs_shape)
    state = learner.init(k_init, inputs.shape, inputs.dtype)
    policy_step, value_of = _acting(method, learner)

    @jax.jit
    def greedy_step(state, fixed, frames):
        return learner.act_greedy(state, method.features(fixed, frames))

    @jax.jit
    def heads_input(state, fixed, frames):
        return learner.embed(state, method.features(fixed, frames))

    return Agent(
        method,
        learner,
        fixed,
        state,
        k_loop,
        inputs,
        policy_step,
        value_of,
        greedy_step,
        heads_input,
    )


def trainable_params(state: ppo.TrainState) -> dict[str, int]:
    """Trainable parameter counts: actor, critic and trunk (the trained encoder, if any)."""
    return {
        "actor": nets.param_count(state.actor_params),
        "critic": nets.param_count(state.critic_params),
        "trunk": nets.param_count(state.trunk_params),
    }


def _inject_fault(update: int, acting=None) -> None:
    """Fault injection for the tests, after update N: ``VRBFN_FAULT=kill@N`` (SIGKILL to the
    trainer), ``sigint@N`` (SIGINT to the trainer), ``groupint@N`` (SIGINT to its whole process
    group, as a terminal's Ctrl-C), ``simkill@N`` (SIGKILL to one ViZDoom simulator) or
    ``actorkill@N`` (SIGKILL to actor 0, with ``actors``)."""
    spec = os.environ.get("VRBFN_FAULT")
    if not spec:
        return
    kind, at = spec.split("@")
    if int(at) != update:
        return
    if kind == "actorkill":
        os.kill(acting.pids[0], signal.SIGKILL)
    elif kind == "simkill":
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


def _plot_curve(path: Path, rows: list[dict], cfg: C.TrainConfig) -> None:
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
    fig.suptitle(f"{cfg.env}: {cfg.method} + PPO, training")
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
        o = ev["outcome"]
        text += f", success {ev['success_rate']:.1%} (outcome {o['mean']:.2f} +- {o['std']:.2f})"
    return text


def _test_episodes(cfg: C.TrainConfig, policy, env_kwargs: dict | None = None) -> dict:
    """EVAL_EPISODES test episodes of ``policy(frames, t) -> actions``: eval.json's summary."""
    t0 = time.perf_counter()
    episodes = evaluate.run_episodes(
        policy,
        cfg.env,
        cfg.seed,
        cfg.eval_episodes,
        cfg.num_envs,
        C.num_workers(cfg),
        C.env_kwargs(cfg) if env_kwargs is None else env_kwargs,
        pin=cfg.pin_cpus,
    )
    return {
        "policy": cfg.eval_policy,
        "seeds": f"SeedSequence([{cfg.seed}, {evaluate.EVAL_BRANCH}]) (training: [seed, 0, u])",
        **evaluate.summarise(episodes, with_success=cfg.env in ("loc", "reach")),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def run_eval(
    cfg: C.TrainConfig, agent: Agent, state, fixed, key, see=None, env_kwargs=None
) -> dict:
    """Test episodes with the trained policy (greedy or sampled, as ``cfg.eval_policy``).

    ``see(frames uint8[N, H, W, C], t) -> uint8[N, H, W, C]``, if given, is what the agent sees
    instead of each frame (the studies' corrupted observations); ``env_kwargs``, if given,
    replace the run's (the studies' other renderings). Training's envs are the default."""
    k_eval = jax.random.fold_in(key, 2)
    # As in training's acting loop (rollout.HostActing): numpy frames straight into the call,
    # and the state that acting reads, which is also the one training's policy_step compiled for.
    state = ppo.for_acting(state)
    if cfg.eval_policy == "greedy":
        act = lambda frames, t: agent.greedy_step(state, fixed, frames)
    else:
        act = lambda frames, t: agent.policy_step(state, fixed, frames, k_eval, jnp.int32(t))[0]
    policy = act if see is None else (lambda frames, t: act(see(frames, t), t))
    return _test_episodes(cfg, policy, env_kwargs)


def random_policy(action_space, seed: int):
    """Uniform random actions over ``action_space``, from their own seed branch:
    ``policy(frames[N, ...], t) -> actions[N]``."""
    import gymnasium as gym

    rng = np.random.default_rng(np.random.SeedSequence([seed, evaluate.EVAL_BRANCH, 1]))
    if isinstance(action_space, gym.spaces.Discrete):
        return lambda frames, t: rng.integers(0, action_space.n, len(frames))
    low, high = action_space.low, action_space.high
    return lambda frames, t: rng.uniform(low, high, (len(frames), *low.shape)).astype(low.dtype)


def _finish(path: Path, ev: dict | None, log, stamp: record.Stamp, **more) -> Outcome:
    """eval.json (the test episodes, and ``more`` such as the training's wall time)."""
    record.write_json(path / "eval.json", {**(ev or {"episodes": 0}), **more}, stamp)
    log(f"done: {path}")
    return Outcome("finished", path, ev)


def _refuse_other_config(cfg: C.TrainConfig, path: Path) -> list[str]:
    """The fields where ``path``'s saved run differs from ``cfg`` (none: no run there, or the
    same). A difference without ``--overwrite`` is refused in one line."""
    try:
        saved = rundir.read_config(path)
    except rundir.RunIOError:
        if not cfg.overwrite:
            raise
        return ["config.json: unreadable"]
    diffs = [] if saved is None else C.differences(saved, C.to_dict(cfg))
    if diffs and not cfg.overwrite:
        raise C.ConfigError(
            f"{path} holds a run with a different config ({'; '.join(diffs)}); "
            "pass --overwrite to replace it, or choose another --runs or --seed"
        )
    return diffs


# What eval.json holds beside the test episodes' summary: how it was made.
MADE = ("record", "train_wall_s")


def read_eval(path: Path, name: str = "eval.json") -> dict | None:
    """An evaluation's summary of its test episodes (as :func:`run_eval` returns it, without
    its record), or None if ``path`` has no such file."""
    data = rundir.read_json(path / name)
    return None if data is None else {k: v for k, v in data.items() if k not in MADE}


def finished(cfg: C.TrainConfig) -> dict | None:
    """``cfg``'s eval.json if its run directory holds this config trained and evaluated, else
    None (nothing there yet, or a run to resume). A different config raises ConfigError."""
    path = rundir.run_path(cfg)
    return None if _refuse_other_config(cfg, path) else read_eval(path)


def train(cfg: C.TrainConfig, log=print, progress: bool | None = None) -> Outcome:
    """Trains, resumes or reports the run directory of ``cfg``, holding its lock throughout
    (:mod:`vrbfn_jax.lock`). See the module docstring."""
    stamp = record.begin()
    cfg = C.validate(cfg)
    path = rundir.run_path(cfg)
    try:
        with lock.hold(path, cfg.break_lock, log):
            return _train(cfg, path, stamp, log, progress)
    except OSError as err:  # a file of the run that cannot be written: one line, nothing lost
        raise rundir.io_failure(err, "writing") from err


def _damaged(path: Path) -> bool:
    """Whether a file that a resume reads (eval.json, metrics.csv) cannot be read."""
    try:
        read_eval(path)
        if (path / "metrics.csv").exists():
            rundir.read_metrics(path)
    except rundir.RunIOError:
        return True
    return False


def _train(cfg: C.TrainConfig, path: Path, stamp: record.Stamp, log, progress) -> Outcome:
    if _refuse_other_config(cfg, path) or (cfg.overwrite and _damaged(path)):
        log(f"--overwrite: removing {path}")
        lock.clear(path)
    elif (ev := read_eval(path)) is not None:
        log(f"{path} is already trained and evaluated; not retraining.")
        if ev.get("episodes"):
            log(f"eval: {_format_eval(ev)}")
        return Outcome("already_done", path, ev)

    env_kwargs = C.env_kwargs(cfg)
    probe = VectorEnv(cfg.env, 1, 0, seed=0, env_kwargs=env_kwargs)
    obs_space, act_space = probe.single_observation_space, probe.single_action_space
    probe.close()
    if cfg.method == "auto":
        from vrbfn_jax import pretrain

        # Before the run directory exists: a refused cache leaves nothing behind.
        pretrain.ensure(cfg, log=log, progress=progress)
    rundir.write_config(path, cfg, stamp)
    if cfg.method == "random":
        ev = None
        if cfg.eval_episodes:
            log(f"{cfg.env} / random: {cfg.eval_episodes} episodes of uniform random actions ...")
            ev = _test_episodes(
                dataclasses.replace(cfg, eval_policy="uniform"), random_policy(act_space, cfg.seed)
            )
            log(f"eval: {_format_eval(ev)}")
        return _finish(path, ev, log, stamp)

    agent = build_agent(cfg, obs_space.shape, act_space)
    counts = trainable_params(agent.state)
    trunk = f" + encoder {counts['trunk']:,}" if counts["trunk"] else ""
    log(
        f"{cfg.env} / {cfg.method} / seed {cfg.seed}: heads' input {agent.inputs.shape} "
        f"{agent.inputs.dtype}; trainable params: actor {counts['actor']:,} + critic "
        f"{counts['critic']:,}{trunk} = {sum(counts.values()):,} "
        f"(paper, {cfg.method}: {methods.PAPER_PARAMS[cfg.method]})"
    )

    ckpt = rundir.Checkpoints(path)
    resume = Resume(0, agent.state, agent.fixed, agent.key, {"episodes": 0, "restarts": 0})
    found = ckpt.restore_latest(
        {"state": agent.state, "fixed": agent.fixed, "key": agent.key}, log=log
    )
    if found is not None:
        _, tree, meta = found
        resume = Resume(int(meta["update"]), tree["state"], tree["fixed"], tree["key"], meta)
        log(
            f"resuming from the checkpoint at update {resume.update} "
            f"({int(resume.state.env_steps):,} steps)"
        )

    status, state = "finished", resume.state
    if resume.update < C.num_updates(cfg):
        status, state = _loop(cfg, agent, resume, ckpt, path, log, progress)
    ckpt.close()
    if status != "finished":
        return Outcome(status, path, None)

    rows = rundir.read_metrics(path)
    _plot_curve(path, rows, cfg)
    ev = None
    if cfg.eval_episodes:
        log(f"evaluating: {cfg.eval_episodes} episodes, {cfg.eval_policy} policy ...")
        ev = run_eval(cfg, agent, state, resume.fixed, resume.key)
        log(f"eval: {_format_eval(ev)}")
    return _finish(path, ev, log, stamp, train_wall_s=round(_train_wall(rows, cfg), 1))


def _train_wall(rows: list[dict], cfg: C.TrainConfig) -> float:
    """The training time of every update in metrics.csv, over all the sessions that made it."""
    batch = cfg.num_envs * cfg.rollout_steps
    return sum(batch / float(r["steps_per_s"]) for r in rows if float(r["steps_per_s"] or 0) > 0)


class Trained(NamedTuple):
    """A fully trained run, restored: its agent and the last checkpoint's contents."""

    path: Path
    agent: Agent
    state: ppo.TrainState
    fixed: dict
    key: jax.Array


def hold_trained(cfg: C.TrainConfig, log=print):
    """The lock of ``cfg``'s run directory, for a command that evaluates or studies it."""
    return lock.hold(rundir.run_path(C.validate(cfg)), cfg.break_lock, log)


def load_trained(cfg: C.TrainConfig) -> Trained:
    """The fully trained run of ``cfg`` from its last checkpoint; a missing, different or
    unfinished run is a ConfigError."""
    cfg = C.validate(cfg)
    path = rundir.run_path(cfg)
    saved = rundir.read_config(path)
    if saved is None:
        raise C.ConfigError(f"no run in {path}; train it first with experiments.train")
    diffs = C.differences(saved, C.to_dict(cfg))
    if diffs:
        raise C.ConfigError(f"{path} holds a different config ({'; '.join(diffs)})")
    if cfg.method == "random":
        raise C.ConfigError("METHOD=random has no trained agent to evaluate or study")
    probe = VectorEnv(cfg.env, 1, 0, env_kwargs=C.env_kwargs(cfg))
    agent = build_agent(cfg, probe.single_observation_space.shape, probe.single_action_space)
    probe.close()
    ckpt = rundir.Checkpoints(path)
    try:
        latest = ckpt.latest()
        if latest != C.num_updates(cfg):
            raise C.ConfigError(f"{path} is not fully trained (last checkpoint: {latest})")
        like = {"state": agent.state, "fixed": agent.fixed, "key": agent.key}
        tree, _ = ckpt.restore(latest, like)
    finally:
        ckpt.close()
    return Trained(path, agent, tree["state"], tree["fixed"], tree["key"])


def reevaluate(cfg: C.TrainConfig, log=print) -> tuple[Path, dict]:
    """Test episodes of a fully trained run with ``cfg.eval_policy`` and ``cfg.eval_episodes``,
    from its last checkpoint, written to ``eval_<policy>.json`` beside its ``eval.json``."""
    stamp = record.begin()
    with hold_trained(cfg, log):
        run = load_trained(cfg)
        path = run.path
        log(f"evaluating {path}: {cfg.eval_episodes} episodes, {cfg.eval_policy} policy ...")
        ev = run_eval(cfg, run.agent, run.state, run.fixed, run.key)
        out = record.write_json(path / f"eval_{cfg.eval_policy}.json", ev, stamp)
    log(f"eval: {_format_eval(ev)}\nwrote {out}")
    return out, ev


class Resume(NamedTuple):
    """Where the loop starts: the update count and what the checkpoint there holds."""

    update: int
    state: ppo.TrainState
    fixed: dict
    key: jax.Array
    meta: dict


def _loop(
    cfg, agent: Agent, resume: Resume, ckpt: rundir.Checkpoints, path: Path, log, progress
) -> tuple[str, ppo.TrainState]:
    """Updates from ``resume.update`` to the last. Returns the run's status and final state."""
    learner, fixed, k_loop = agent.learner, resume.fixed, resume.key
    state, start, meta = resume.state, resume.update, resume.meta
    total = C.num_updates(cfg)
    batch_steps = cfg.num_envs * cfg.rollout_steps
    n, t_len = cfg.num_envs, cfg.rollout_steps
    k_act, k_upd = jax.random.fold_in(k_loop, 0), jax.random.fold_in(k_loop, 1)
    episodes_total = int(meta["episodes"])
    restarts_before = int(meta["restarts"])
    metrics_log = rundir.MetricsLog(path, start)
    use_bar = sys.stderr.isatty() if progress is None else progress
    bar = None
    if use_bar:
        from tqdm import tqdm

        bar = tqdm(
            total=total * batch_steps,
            initial=start * batch_steps,
            unit="step",
            unit_scale=True,
            dynamic_ncols=True,
        )
    log_every = max(1, total // 20)

    acting = None
    status = "finished"

    def save(update):
        ckpt.save(
            update,
            {"state": state, "fixed": fixed, "key": k_loop},
            {
                "update": update,
                "episodes": episodes_total,
                "restarts": restarts_before + acting.restarts,
            },
        )

    try:
        with _Interrupt() as interrupt:
            acting = rollout.make(cfg, agent, fixed, k_act, _env_seed(cfg, start))
            for u in range(start, total):
                t_row = time.perf_counter()
                got = acting.collect(state, u)
                rets = [ep["return"] for ep in got.episodes]
                natives = [ep["native_return"] for ep in got.episodes]
                lengths = [ep["length"] for ep in got.episodes]
                t0 = time.perf_counter()
                new_state, m = learner.update(state, got.batch, jax.random.fold_in(k_upd, u))
                m = jax.device_get(m)
                t_learn = time.perf_counter() - t0
                if m["nonfinite"]:
                    log(
                        f"error: non-finite loss at update {u + 1}; stopping. The last good "
                        f"checkpoint (update {ckpt.latest()}) is kept in {ckpt.dir}."
                    )
                    return "nonfinite", state
                state = new_state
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
                    "time_sim_s": got.time_sim_s,
                    "time_act_s": got.time_act_s,
                    "time_learn_s": t_learn,
                    "restarts": restarts_before + acting.restarts,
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
                        acting.reset(_env_seed(cfg, done))
                _inject_fault(done, acting)
                if interrupt.requested and done < total:
                    if ckpt.latest() != done:
                        save(done)
                    log(
                        f"interrupted: checkpoint saved at update {done}. Run the same command "
                        "again to resume."
                    )
                    return "interrupted", state
    finally:
        if bar is not None:
            bar.close()
        metrics_log.close()
        if acting is not None:
            acting.close()
    return status, state
