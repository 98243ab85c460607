"""Rollout collection: where the policy acts on the envs, one rollout of T steps per update.

Place in the data flow: envs -> **acting** -> rollout buffer -> ``ppo.update``. The trainer asks
for one rollout per update, ``collect(state, update)``, and gets the device batch back. Two
layouts behind that one call (:func:`make`):

- :class:`HostActing` (``actors=0``, the default, and the layout of every committed run): one
  jitted ``policy_step`` per env step here, on all N frames, then one vector-env step, whose
  ViZDoom engines the env threads step at once. Acting and stepping take turns.
- :class:`ActorActing` (``actors=W``): the layout of Sample Factory's rollout workers. W
  processes, each pinned to its share of the CPUs with its N/W envs and a JAX of its own (whose
  thread pool has that share), act and step their envs for the whole rollout; the trainer only
  updates and sends the new params. On this project's 2-core VMs neither CPU then waits for the
  other (``results/README.md``, issue 11). PPO is the same, but not the floats: XLA's products
  on N/W frames round differently from the same rows of N frames. So a run depends on W (it is
  compared on resume) and does not reproduce an ``actors=0`` run bit for bit.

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
import jax.numpy as jnp
import numpy as np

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
      policy_step, value_of, inputs: the agent's, as in :class:`~vrbfn_jax.train.Agent`.
      fixed: the frozen extractor's params.
      k_act: the acting key.
      rollout_steps: T.
    """

    def __init__(self, venv, policy_step, value_of, inputs, fixed, k_act, rollout_steps):
        self.venv, self.policy_step, self.value_of = venv, policy_step, value_of
        self.fixed, self.k_act, self.t_len = fixed, k_act, rollout_steps
        self.buf = bridge.RolloutBuffer(rollout_steps, venv.num_envs, inputs.shape, inputs.dtype)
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
        policy_step, value_of = self.policy_step, self.value_of
        fixed, buf, obs = self.fixed, self.buf, self.obs
        state = ppo.for_acting(state)
        t_sim = t_act = 0.0
        episodes = []
        for t in range(self.t_len):
            step = update * self.t_len + t
            t0 = time.perf_counter()
            # The frames go in as numpy, moved by the jitted call itself: a transfer of their
            # own would be one more JAX call per step, and the first JAX call after the engines
            # ran costs about 0.1 ms here (cold caches). One host transfer for the four
            # outputs, not four synchronising ones.
            action, logp, value, feats = jax.device_get(
                policy_step(state, fixed, obs, self.k_act, np.int32(step))
            )
            t1 = time.perf_counter()
            obs, reward, term, trunc, info = self.venv.step(action)
            t2 = time.perf_counter()
            buf.add(t, feats, action, logp, value, reward, term, trunc)
            if trunc.any():
                buf.final_values[t] = np.asarray(value_of(state, fixed, info["final_obs"]))
            episodes += [ep for _, ep in info["episodes"]]
            t_act += t1 - t0 + (time.perf_counter() - t2)
            t_sim += t2 - t1
        self.obs = obs
        batch = buf.finish(np.asarray(value_of(state, fixed, obs)))
        return Collected(batch, episodes, t_act, t_sim)

    def close(self) -> None:
        self.venv.close()


# ----------------------------------------------------------------------------------------------
# Actor processes


class _Died(Exception):
    """An actor process that stopped answering."""


def _actor(conn, cfg, w, seeds, fixed, key_data, cpus):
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
        from vrbfn_jax import config as C
        from vrbfn_jax.train import acting_steps

        # Stepped in order on this process's CPUs: threads would only contend here.
        venv = VectorEnv(
            cfg.env, len(seeds), env_kwargs=C.env_kwargs(cfg), threads=False, env_seeds=seeds
        )
        space = venv.single_observation_space.shape, venv.single_action_space
        inputs, policy_step, value_of = acting_steps(cfg, fixed, *space)
        k_act = jax.random.fold_in(jax.random.wrap_key_data(key_data), w)
        acting = HostActing(
            venv, policy_step, value_of, inputs, jax.device_put(fixed), k_act, cfg.rollout_steps
        )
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
                got = acting.collect(jax.device_put(state), update)
            said = [str(m.message) for m in caught]
            rebuilt = acting.restarts - restarts
            out = (jax.device_get(got.batch), got.episodes, said, rebuilt, got.time_sim_s)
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
      cfg: the run's :class:`~vrbfn_jax.config.TrainConfig`; each actor builds its acting
        functions from it.
      fixed: the frozen extractor's params.
      k_act: the acting key; actor w acts with ``fold_in(k_act, w)``.
      seed: the env seed spec of the first reset, derived as in ``VectorEnv``.
      actors: W, which divides ``num_envs``.

    An actor that dies (killed, or an error outside its envs' steps) is restarted with fresh env
    seeds derived from its old ones, and its part of the rollout is collected again, with a
    warning. A simulator that dies inside an actor is rebuilt there, as in the vector env.
    """

    def __init__(self, cfg, fixed, k_act, seed, actors: int):
        self.cfg, self.w = cfg, actors
        self.n, self.t_len, self.per = cfg.num_envs, cfg.rollout_steps, cfg.num_envs // actors
        self.fixed = jax.device_get(fixed)
        self.key_data = np.asarray(jax.random.key_data(k_act))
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
        args = (child, self.cfg, w, seeds, self.fixed, self.key_data, self._cpus[w])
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
        host_state = jax.device_get(ppo.for_acting(state))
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
        batch = jax.tree.map(lambda *parts: jnp.concatenate(parts, axis=1), *batches)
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


def make(cfg, agent, fixed, k_act, seed) -> HostActing | ActorActing:
    """The run's acting layout: in this process (``cfg.actors == 0``) or in actor processes.
    ``seed`` is the env seed spec of the first reset."""
    if cfg.actors:
        return ActorActing(cfg, fixed, k_act, seed, cfg.actors)
    from vrbfn_jax import config as C

    venv = VectorEnv(
        cfg.env,
        cfg.num_envs,
        C.num_workers(cfg),
        seed=seed,
        env_kwargs=C.env_kwargs(cfg),
        pin=cfg.pin_cpus,
    )
    return HostActing(
        venv, agent.policy_step, agent.value_of, agent.inputs, fixed, k_act, cfg.rollout_steps
    )
