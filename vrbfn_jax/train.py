"""The training host loop: a rollout (envs -> the agent's step -> storage) -> PPO update, repeated.

Place in the data flow: the top. One call of :func:`train` resolves the config once
(``config.resolve``), builds the agent (``agent.build``) and runs (or resumes, or reports) one
run directory: per update, one rollout from :mod:`vrbfn_jax.rollout` (in this process or in
actor processes, ``cfg.actors``), one jitted ``update``, a metrics row, and a checkpoint every
``checkpoint_every`` updates; then the agent kept (:mod:`vrbfn_jax.kept`) and the test
episodes (:mod:`vrbfn_jax.evaluate`). Everything
random derives from ``cfg.seed``:

- ``jax.random.key(seed)`` splits into the extractor's key, the heads' init key and the loop key;
  the loop key gives each env step's action key by ``fold_in(step)`` and each update's key by
  ``fold_in(update)``, so a resumed run needs only the loop key and the counters;
- env seeds derive from ``SeedSequence([seed, 0, u])``, where u is the update at which the envs
  were last reset. Envs are reset at every checkpoint, so a run resumed from a checkpoint replays
  the uninterrupted run bit for bit on CPU. (Episodes in flight at a checkpoint are cut there,
  like a time limit; they bootstrap and are not counted in the returns.)
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from vrbfn_jax import agent as A
from vrbfn_jax import bridge, evaluate, kept, lock, ppo, record, rollout, rundir
from vrbfn_jax import config as C


class Outcome(NamedTuple):
    status: str  # "finished", "already_done", "interrupted" or "nonfinite"
    path: Path
    eval: dict | None


class _Interrupt:
    """First Ctrl-C or SIGTERM: finish the current update, checkpoint and stop. Second: stop at
    once. SIGTERM is what a batch scheduler (SLURM, Kubernetes) or ``kill`` sends before its
    SIGKILL, so a preempted run keeps its last update as a Ctrl-C'd one does."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.requested = False
        self._previous = {}

    def __enter__(self):
        try:
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread: no handler, the signals behave as usual
            self._previous = {}
        return self

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)


# Called after each update as ``hook(update, acting)`` (``acting``: the rollout layout): for tools
# that watch a run from inside, and for the tests, which inject their faults here.
AFTER_UPDATE: list[Callable] = []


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


def _finish(path: Path, ev: dict | None, log, stamp: record.Stamp, **more) -> Outcome:
    """eval.json (the test episodes, and ``more`` such as the training's wall time)."""
    record.write_json(path / "eval.json", {**(ev or {"episodes": 0}), **more}, stamp)
    log(f"done: {path}")
    return Outcome("finished", path, ev)


def _refuse_other_config(cfg: C.TrainConfig, path: Path) -> list[str]:
    """The fields where ``path``'s saved run differs from ``cfg`` (none: no run there, or the
    same). A difference without ``--overwrite`` is refused in one line."""
    try:
        diffs = rundir.compare(path, C.to_dict(cfg)) or []
    except rundir.RunIOError:
        if not cfg.overwrite:
            raise
        return ["config.json: unreadable"]
    if diffs and not cfg.overwrite:
        raise C.ConfigError(
            f"{path} holds a run with a different config ({'; '.join(diffs)}); "
            "pass --overwrite to replace it, or choose another --runs or --seed"
        )
    return diffs


def finished(cfg: C.TrainConfig) -> dict | None:
    """``cfg``'s eval.json if its run directory holds this config trained and evaluated, else
    None (nothing there yet, or a run to resume). A different config raises ConfigError."""
    path = rundir.run_path(cfg)
    return None if _refuse_other_config(cfg, path) else evaluate.read_eval(path)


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
        evaluate.read_eval(path)
        if (path / "metrics.csv").exists():
            rundir.read_metrics(path)
    except rundir.RunIOError:
        return True
    return False


def _train(cfg: C.TrainConfig, path: Path, stamp: record.Stamp, log, progress) -> Outcome:
    if _refuse_other_config(cfg, path) or (cfg.overwrite and _damaged(path)):
        log(f"--overwrite: removing {path}")
        lock.clear(path)
    elif (ev := evaluate.read_eval(path)) is not None:
        log(f"{path} is already trained and evaluated; not retraining.")
        if ev.get("episodes"):
            log(f"eval: {evaluate.format_eval(ev)}")
        return Outcome("already_done", path, ev)

    plan = C.resolve(cfg)
    if cfg.method == "auto":
        from vrbfn_jax import pretrain

        # Before the run directory exists: a refused cache leaves nothing behind.
        pretrain.ensure(plan, log=log, progress=progress)
    rundir.write_config(path, cfg, stamp)
    if cfg.method == "random":
        return _finish(path, _random_episodes(plan, log), log, stamp)

    agent = A.build(plan)
    _log_agent(plan, agent, log)
    if agent.report is not None:
        _record_draw(path, agent.report, stamp, log)
    ckpt = rundir.Checkpoints(path)
    resume = Resume(0, agent.state, agent.fixed, agent.key, {"episodes": 0, "restarts": 0})
    like = {"state": agent.state, "fixed": agent.fixed, "key": agent.key}
    found = ckpt.restore_latest(like, log, evaluate.upgrade_checkpoint)
    if found is not None:
        _, tree, meta = found
        resume = Resume(int(meta["update"]), tree["state"], tree["fixed"], tree["key"], meta)
        log(
            f"resuming from the checkpoint at update {resume.update} "
            f"({int(resume.state.env_steps):,} steps)"
        )

    status, state = "finished", resume.state
    if resume.update < plan.num_updates:
        status, state = _loop(plan, agent, resume, ckpt, path, log, progress)
    ckpt.close()
    if status != "finished":
        return Outcome(status, path, None)

    kept.write(path, plan, agent.method, state, resume.fixed, stamp)
    rows = rundir.read_metrics(path)
    _plot_curve(path, rows, cfg)
    ev = None
    if cfg.eval_episodes:
        log(f"evaluating: {cfg.eval_episodes} episodes, {cfg.eval_policy} policy ...")
        ev = evaluate.run_eval(plan, agent.acting, state, resume.fixed, resume.key)
        log(f"eval: {evaluate.format_eval(ev)}")
    return _finish(path, ev, log, stamp, train_wall_s=round(_train_wall(rows, plan), 1))


def _random_episodes(plan: C.Plan, log) -> dict | None:
    """METHOD=random: the test episodes of uniform random actions (no training)."""
    cfg = plan.cfg
    if not cfg.eval_episodes:
        return None
    log(f"{cfg.env} / random: {cfg.eval_episodes} episodes of uniform random actions ...")
    policy = evaluate.random_policy(plan.action_space, cfg.seed)
    ev = evaluate.test_episodes(plan, policy, "uniform")
    log(f"eval: {evaluate.format_eval(ev)}")
    return ev


def _log_agent(plan: C.Plan, agent: A.Agent, log) -> None:
    cfg, inputs = plan.cfg, agent.acting.inputs
    counts = A.trainable_params(agent.state)
    trunk = f" + encoder {counts['trunk']:,}" if counts["trunk"] else ""
    log(
        f"{cfg.env} / {cfg.method} / seed {cfg.seed}: heads' input {inputs.shape} "
        f"{inputs.dtype}; trainable params: actor {counts['actor']:,} + critic "
        f"{counts['critic']:,}{trunk} = {sum(counts.values()):,} "
        f"(paper, {cfg.method}: {A.PAPER_PARAMS[cfg.method]})"
    )


def _record_draw(path: Path, report: dict, stamp: record.Stamp, log) -> None:
    """fields.json: which dark fields were pruned or redrawn before training (written once: a
    resumed run draws the same)."""
    n, dark = report["fields"], len(report["dark"])
    if report["mode"] == "prune":
        what = f"{len(report['kept'])} of {n} fields kept"
    else:
        what = f"redrawn in {report['rounds']} round(s), {len(report['dark_after'])} still dark"
    log(f"dark fields at tau {report['tau']}: {dark} of {n} on {report['frames']} frames; {what}")
    if not (path / "fields.json").exists():
        record.write_json(path / "fields.json", report, stamp)


# Snapshots of fields that train (fields.npz), over the run; fixed ones are kept as drawn.
SNAPSHOTS = 20


class _Fields:
    """The run's ``fields.npz``: the receptive fields as drawn, and, for a method whose fields
    train, after every ``1/SNAPSHOTS`` of the updates and the last."""

    def __init__(self, agent: A.Agent, path: Path, start: int, total: int):
        self.fields, self.path, self.total = agent.method.fields, path, total
        self.every = max(1, total // SNAPSHOTS) if agent.method.trunk is not None else 0
        self.snaps = {}
        if self.fields is None:
            return
        self.snaps = {u: f for u, f in rundir.read_fields(path).items() if u <= start}
        if 0 not in self.snaps:
            self.take(0, agent.state, agent.fixed)

    def take(self, done: int, state: ppo.TrainState, fixed: dict) -> None:
        if self.fields is None:  # no receptive fields (the CNNs, auto, resnet)
            return
        if done and not (self.every and (done % self.every == 0 or done == self.total)):
            return
        self.snaps[done] = bridge.to_host(self.fields(state.params.trunk, fixed))
        rundir.write_fields(self.path, self.snaps)


def _train_wall(rows: list[dict], plan: C.Plan) -> float:
    """The training time of every update in metrics.csv, over all the sessions that made it."""
    batch = plan.batch_steps
    return sum(batch / float(r["steps_per_s"]) for r in rows if float(r["steps_per_s"] or 0) > 0)


class Resume(NamedTuple):
    """Where the loop starts: the update count and what the checkpoint there holds."""

    update: int
    state: ppo.TrainState
    fixed: dict
    key: jax.Array
    meta: dict


class _Progress:
    """A tqdm bar on a terminal (or when asked), else a log line every 5 % of the updates.

    Both show returns over the episodes that ended since the last line (the bar: the last 100),
    not metrics.csv's per-update means: on a long-episode task most updates end no episode, and
    one update's mean would read as nan."""

    def __init__(self, plan: C.Plan, start: int, progress: bool | None, log):
        self.total, self.batch, self.log = plan.num_updates, plan.batch_steps, log
        self.every = max(1, self.total // 20)
        self.window: list[dict] = []
        self.bar = None
        if sys.stderr.isatty() if progress is None else progress:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.total * self.batch,
                initial=start * self.batch,
                unit="step",
                unit_scale=True,
                dynamic_ncols=True,
            )

    def _means(self) -> tuple[float, float] | None:
        """The window's mean paper and native returns; None while it holds no episode."""
        if not self.window:
            return None
        return tuple(_mean([e[k] for e in self.window]) for k in ("return", "native_return"))

    def show(self, row: dict, episodes: list[dict]) -> None:
        """``episodes``: those that ended in update ``row["update"]`` (rollout.Collected's)."""
        done = row["update"]
        self.window.extend(episodes)
        if self.bar is not None:
            self.window = self.window[-100:]
            self.bar.update(self.batch)
            if means := self._means():
                self.bar.set_postfix(ret=f"{means[0]:.3f}", native=f"{means[1]:.1f}", refresh=False)
        elif done % self.every == 0 or done == self.total:
            n, means = len(self.window), self._means()
            returns = (
                f"return {means[0]:.3f}  native {means[1]:.2f} over {n} episode{'s' * (n != 1)}"
                if means
                else "no episode ended since the last line"
            )
            self.log(
                f"update {done}/{self.total}  steps {row['env_steps']:,}  {returns}  "
                f"{row['steps_per_s']:.0f} steps/s  restarts {row['restarts']}"
            )
            self.window = []

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _row(done: int, state, got: rollout.Collected, metrics: dict, times: dict, counts: dict):
    """metrics.csv's row of update ``done``."""
    eps = got.episodes
    return {
        "update": done,
        "env_steps": int(state.env_steps),
        "episodes": counts["episodes"],
        "return_mean": _mean([ep["return"] for ep in eps]),
        "native_return_mean": _mean([ep["native_return"] for ep in eps]),
        "length_mean": _mean([ep["length"] for ep in eps]),
        **{k: float(v) for k, v in metrics.items()},
        "steps_per_s": times["batch"] / times["wall"],
        "time_sim_s": got.time_sim_s,
        "time_act_s": got.time_act_s,
        "time_learn_s": times["learn"],
        "restarts": counts["restarts"],
    }


def _loop(
    plan: C.Plan,
    agent: A.Agent,
    resume: Resume,
    ckpt: rundir.Checkpoints,
    path: Path,
    log,
    progress,
) -> tuple[str, ppo.TrainState]:
    """Updates from ``resume.update`` to the last. Returns the run's status and final state."""
    cfg, total = plan.cfg, plan.num_updates
    state, fixed, k_loop, start = resume.state, resume.fixed, resume.key, resume.update
    k_act, k_upd = jax.random.fold_in(k_loop, 0), jax.random.fold_in(k_loop, 1)
    restarts_before = int(resume.meta["restarts"])
    counts = {"episodes": int(resume.meta["episodes"]), "restarts": restarts_before}
    metrics_log = rundir.MetricsLog(path, start)
    snapshots = _Fields(agent, path, start, total)
    shown = _Progress(plan, start, progress, log)
    acting = None

    def save(update):
        meta = {"update": update, "episodes": counts["episodes"], "restarts": counts["restarts"]}
        ckpt.save(update, {"state": state, "fixed": fixed, "key": k_loop}, meta)

    try:
        with _Interrupt() as interrupt:
            acting = rollout.make(plan, agent.acting, fixed, k_act, _env_seed(cfg, start))
            for u in range(start, total):
                t_row = time.perf_counter()
                got = acting.collect(state, u)
                t0 = time.perf_counter()
                new_state, m = agent.learner.update(state, got.batch, jax.random.fold_in(k_upd, u))
                m = bridge.to_host(m)
                t_learn = time.perf_counter() - t0
                if m["nonfinite"]:
                    log(
                        f"error: non-finite loss at update {u + 1}; stopping. The last good "
                        f"checkpoint (update {ckpt.latest()}) is kept in {ckpt.dir}."
                    )
                    return "nonfinite", state
                state, done = new_state, u + 1
                counts["episodes"] += len(got.episodes)
                counts["restarts"] = restarts_before + acting.restarts
                times = {"batch": plan.batch_steps, "wall": time.perf_counter() - t_row}
                row = _row(done, state, got, m, {**times, "learn": t_learn}, counts)
                metrics_log.write(row)
                snapshots.take(done, state, fixed)
                shown.show(row, got.episodes)
                if done % cfg.checkpoint_every == 0 or done == total:
                    save(done)
                    if done < total:
                        acting.reset(_env_seed(cfg, done))
                for hook in AFTER_UPDATE:
                    hook(done, acting)
                if interrupt.requested and done < total:
                    if ckpt.latest() != done:
                        save(done)
                    log(
                        f"interrupted: checkpoint saved at update {done}. Run the same command "
                        "again to resume."
                    )
                    return "interrupted", state
    finally:
        shown.close()
        metrics_log.close()
        if acting is not None:
            acting.close()
    return "finished", state
