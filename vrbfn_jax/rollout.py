"""Rollout collection: where the policy acts on the envs, one rollout of T steps per update.

Place in the data flow: envs -> **acting** (the agent's jitted step, through ``bridge``) ->
the rollout's storage -> ``ppo.update``. The trainer asks for one rollout per update,
``collect(state, update)``, and gets the device batch back. Two layouts behind that one call
(:func:`make`):

- :class:`HostActing` (``actors=0``, the default): one jitted ``policy_step`` per env step
  here, on all N frames, then one vector-env step, whose ViZDoom engines the env threads step
  at once. Acting and stepping take turns.
- :class:`ActorActing` (``actors=W``): the layout of Sample Factory's rollout workers. W
  processes, each pinned to its share of the CPUs with its N/W envs and a JAX of its own (whose
  thread pool has that share), act and step their envs for the whole rollout; the trainer only
  updates and sends the new params. On 2-core machines neither CPU then waits for the other.
  PPO is the same, but not the floats: XLA's products on N/W frames round differently from the
  same rows of N frames. So a run depends on W (it is compared on resume) and does not
  reproduce an ``actors=0`` run bit for bit.

In both, step s of the run acts with a key from ``fold_in(k_act, s)`` (actor w: from
``fold_in(fold_in(k_act, w), s)``), and the env seeds are those given, so a run is bit-identical
on CPU for a given config, resumed or not.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
from typing import NamedTuple

import jax
import numpy as np

from vrbfn_jax import agent as A
from vrbfn_jax import bridge, ppo
from vrbfn_jax.envs import vector
from vrbfn_jax.envs.vector import VectorEnv


class Collected(NamedTuple):
    """One rollout.

    Attributes:
      batch: the device :class:`~vrbfn_jax.ppo.Batch` of [T, N] arrays.
      episodes: the stats of the episodes that ended in it (``return``, ``native_return``,
        ``length``, ``tics``), in env order within each step.
      time_act_s: seconds of the rollout spent acting (or, with actors, not stepping).
      time_sim_s: seconds spent stepping the envs.
    """

    batch: ppo.Batch
    episodes: list[dict]
    time_act_s: float
    time_sim_s: float


class HostActing:
    """Acting in this process (see the module docstring): one rollout of ``venv``'s envs.

    Args:
      venv: the :class:`~vrbfn_jax.envs.vector.VectorEnv` stepped.
      acting: the agent's jitted steps (:class:`~vrbfn_jax.agent.Acting`).
      fixed: the frozen extractor's params.
      k_act: the acting key.
      rollout_steps: T.
    """

    def __init__(self, venv, acting: A.Acting, fixed, k_act, rollout_steps):
        self.venv, self.acting = venv, acting
        self.fixed, self.k_act, self.t_len = fixed, k_act, rollout_steps
        self.buf = bridge.RolloutBuffer(rollout_steps, venv.num_envs, acting.inputs, acting.actions)
        self.obs = venv.reset()

    @property
    def restarts(self) -> int:
        """Simulators rebuilt and workers restarted so far."""
        return self.venv.restarts

    def reset(self, seed=None, env_seeds=None) -> None:
        """Resets every env from the seed spec ``seed`` (the trainer does so at checkpoints),
        or with ``env_seeds``."""
        self.obs = self.venv.reset(seed=seed, env_seeds=env_seeds)

    def collect(self, state: ppo.TrainState, update: int) -> Collected:
        acting, fixed, buf, obs = self.acting, self.fixed, self.buf, self.obs
        state = acting.prepare(state)
        t_sim = t_act = 0.0
        episodes = []
        buf.start()
        for t in range(self.t_len):
            step = np.int32(update * self.t_len + t)
            t0 = time.perf_counter()
            action = buf.act(acting.policy_step, state, fixed, obs, self.k_act, step, t=t)
            t1 = time.perf_counter()
            obs, reward, term, trunc, info = self.venv.step(action)
            t2 = time.perf_counter()
            buf.add(t, reward, term, trunc)
            if trunc.any():
                buf.final(acting.value_of, state, fixed, info["final_obs"], t=t)
            episodes += [ep for _, ep in info["episodes"]]
            t_act += t1 - t0 + (time.perf_counter() - t2)
            t_sim += t2 - t1
        self.obs = obs
        batch = buf.finish(acting.value_of, state, fixed, obs)
        return Collected(batch, episodes, t_act, t_sim)

    def close(self) -> None:
        self.venv.close()


# ----------------------------------------------------------------------------------------------
# Actor processes


class _Died(Exception):
    """An actor process that stopped answering."""


def _actor(conn, plan, w, seeds, fixed, key_data, cpus):
    """Actor process w: its envs (``seeds``) and its JAX, on ``cpus``, acting as
    :class:`HostActing` does. Per ``collect`` message, one rollout: ``(host batch, episodes,
    warnings, simulator rebuilds, time_sim_s)``."""
    # Before JAX starts, so that its thread pool gets the actor's CPUs, as the engines do.
    workdir = vector.child_setup(cpus, "vrbfn_actor_")
    # Actors act on the CPU, by design (small batches). It also keeps W processes from each
    # claiming most of a GPU's memory, as JAX does by default.
    jax.config.update("jax_platforms", "cpu")
    acting = None
    try:
        # Stepped in order on this process's CPUs: threads would only contend here.
        venv = VectorEnv(
            plan.cfg.env, len(seeds), env_kwargs=plan.env_kwargs, threads=False, env_seeds=seeds
        )
        steps = A.acting_of(plan, fixed)
        k_act = jax.random.fold_in(jax.random.wrap_key_data(key_data), w)
        acting = HostActing(venv, steps, bridge.to_device(fixed), k_act, plan.cfg.rollout_steps)
        conn.send(("ok", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "close":
                break
            if cmd == "reset":
                acting.reset(env_seeds=arg)
                conn.send(("ok", None))
                continue
            state, update = arg
            restarts = acting.restarts
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")  # the trainer shows them, once each
                # The params once per rollout, not at every step.
                got = acting.collect(bridge.to_device(state), update)
            said = [str(m.message) for m in caught]
            rebuilt = acting.restarts - restarts
            # The actor's part of the rollout in one message.
            out = (bridge.to_host(got.batch), got.episodes, said, rebuilt, got.time_sim_s)
            conn.send(("ok", out))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass  # the trainer is gone: close the simulators rather than orphan them
    except Exception as err:  # noqa: BLE001 - report it to the trainer, which raises it
        vector.report(conn, err)
    finally:
        if acting is not None:
            acting.close()
        workdir.cleanup()


class ActorActing:
    """Acting in W actor processes (see the module docstring), each a :class:`HostActing` of
    its own share of the envs.

    Args:
      plan: the run's :class:`~vrbfn_jax.config.Plan`; each actor builds its acting functions
        from it.
      fixed: the frozen extractor's params.
      k_act: the acting key; actor w acts with ``fold_in(k_act, w)``.
      seed: the env seed spec of the first reset, derived as in ``VectorEnv``.
      actors: W, which divides ``num_envs``.

    An actor that dies (killed, or an error outside its envs' steps) is restarted with fresh env
    seeds derived from its old ones, and its part of the rollout is collected again, with a
    warning. A simulator that dies inside an actor is rebuilt there, as in the vector env.
    """

    def __init__(self, plan, fixed, k_act, seed, actors: int):
        cfg = plan.cfg
        self.plan, self.w = plan, actors
        self.n, self.t_len, self.per = cfg.num_envs, cfg.rollout_steps, cfg.num_envs // actors
        self.fixed = bridge.to_host(fixed)
        self.key_data = bridge.to_host(jax.random.key_data(k_act))
        self.restarts = 0
        self._ctx = mp.get_context("forkserver")
        pin = cfg.pin_cpus and vector._CAN_PIN
        cpus = sorted(os.sched_getaffinity(0)) if pin else []
        self._cpus = [vector._share(cpus, w, actors) if pin else [] for w in range(actors)]
        self._procs, self._conns = [None] * actors, [None] * actors
        self.reset(seed, start=True)

    @property
    def pids(self) -> list[int]:
        """The actor processes' PIDs (the fault tests kill one)."""
        return [p.pid for p in self._procs]

    def _part(self, w, seeds):
        return seeds[w * self.per : (w + 1) * self.per]

    def _send(self, w, msg) -> None:
        try:
            self._conns[w].send(msg)
        except OSError:
            pass  # the actor is dead: _recv finds out and restarts it

    def _start(self, w, seeds):
        parent, child = self._ctx.Pipe()
        args = (child, self.plan, w, seeds, self.fixed, self.key_data, self._cpus[w])
        proc = self._ctx.Process(target=_actor, args=args, daemon=True)
        proc.start()
        child.close()
        self._procs[w], self._conns[w] = proc, parent

    def _recv(self, w):
        """Actor w's reply; raises ``_Died`` if it is gone, RuntimeError if it failed."""
        try:
            status, payload = vector.reply(self._conns[w])
        except (EOFError, OSError, TimeoutError) as err:
            raise _Died(err) from None
        if status == "error":
            raise RuntimeError(f"actor {w} failed: {payload}")
        return payload

    def _restart(self, w, err):
        self.restarts += 1
        warnings.warn(f"actors: actor {w} died ({err}); restarting it", stacklevel=3)
        vector.stop(self._procs[w])
        seeds = vector._env_seeds(self._seeds[w * self.per] + self.restarts, self.per)
        self._start(w, seeds)
        self._recv(w)

    def reset(self, seed, start: bool = False) -> None:
        """Resets every env from the seed spec ``seed`` (derived as in ``VectorEnv``)."""
        self._seeds = vector._env_seeds(seed, self.n)
        for w in range(self.w):
            if start:
                self._start(w, self._part(w, self._seeds))
            else:
                self._send(w, ("reset", self._part(w, self._seeds)))
        for w in range(self.w):
            try:
                self._recv(w)
            except _Died as err:
                if start:
                    raise RuntimeError(f"actor {w} failed to start: {err.args[0]}") from None
                self._restart(w, err.args[0])

    def collect(self, state: ppo.TrainState, update: int) -> Collected:
        t0 = time.perf_counter()
        host_state = bridge.to_host(ppo.for_acting(state))
        for w in range(self.w):
            self._send(w, ("collect", (host_state, update)))
        batches, episodes, t_sims = [], [], []
        for w in range(self.w):
            while True:
                try:
                    batch, eps, said, rebuilt, t_sim = self._recv(w)
                    break
                except _Died as err:  # a new actor collects its part again
                    self._restart(w, err.args[0])
                    self._send(w, ("collect", (host_state, update)))
            batches.append(batch)
            episodes += eps
            t_sims.append(t_sim)
            self.restarts += rebuilt
            for m in said:
                warnings.warn(f"actor {w}: {m}", stacklevel=2)
        # Each actor's envs are a contiguous block of the run's: their columns, in order.
        batch = bridge.join(batches)
        t_sim = float(np.mean(t_sims))
        return Collected(batch, episodes, time.perf_counter() - t0 - t_sim, t_sim)

    def close(self) -> None:
        for w, conn in enumerate(self._conns):
            try:
                conn.send(("close", None))
            except OSError:
                pass
            self._procs[w].join(timeout=10)
            vector.stop(self._procs[w])


def make(plan, acting: A.Acting, fixed, k_act, seed) -> HostActing | ActorActing:
    """The run's acting layout: in this process (``actors == 0``) or in actor processes.
    ``seed`` is the env seed spec of the first reset."""
    cfg = plan.cfg
    if cfg.actors:
        return ActorActing(plan, fixed, k_act, seed, cfg.actors)
    venv = VectorEnv(
        cfg.env,
        cfg.num_envs,
        plan.num_workers,
        seed=seed,
        env_kwargs=plan.env_kwargs,
        pin=cfg.pin_cpus,
    )
    return HostActing(venv, acting, fixed, k_act, cfg.rollout_steps)
