"""Batched host-side stepping: N copies of one env in worker processes, frames in shared memory.

Place in the data flow: envs (here) -> ``uint8[N, H, W, 3]`` numpy batch -> bridge -> extract.
Each of W workers steps N/W envs in turn; frames land in one shared-memory block, so only small
arrays cross the pipes. Episodes reset themselves on the step that ends them; that step's real
final frame is returned in ``final_obs`` so the learner can bootstrap a truncated episode.

Workers start with ``forkserver``, which is safe after JAX has started its threads. A simulator
that dies (its process killed, or any error in ``step``) is rebuilt in its worker, and a worker
that dies is restarted; the episode in flight is reported as truncated, with a warning.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import tempfile
import threading
import traceback
import warnings
from multiprocessing import shared_memory

import numpy as np

_REPLY_TIMEOUT_S = 120.0
# CPU affinity is a Linux call; elsewhere the envs run unpinned.
_CAN_PIN = hasattr(os, "sched_setaffinity")


def _make(name: str, kwargs: dict):
    import vrbfn_jax.envs as envs  # registers the ids in the worker

    return envs.make(name, **kwargs)


def _env_seeds(seed, n: int) -> list[int]:
    """Independent per-env seeds derived from one seed."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n)]


def _seeds(seed, env_seeds, n: int) -> list[int]:
    """The N per-env seeds: ``env_seeds`` as given, or derived from ``seed``."""
    if env_seeds is None:
        return _env_seeds(seed, n)
    if len(env_seeds) != n:
        raise ValueError(f"expected {n} env seeds, got {len(env_seeds)}")
    return [int(s) for s in env_seeds]


def report(conn, err: Exception) -> None:
    """Sends a child's failure to its parent, which raises it (a pipe already gone: nothing)."""
    try:
        conn.send(("error", f"{type(err).__name__}: {err}\n{traceback.format_exc()}"))
    except OSError:
        pass


def _share(cpus: list[int], i: int, n: int) -> list[int]:
    """Part i of n of ``cpus``, in contiguous shares (one CPU each when n > len(cpus))."""
    k = len(cpus)
    return cpus[i * k // n : max((i + 1) * k // n, i * k // n + 1)]


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(threading.get_native_id(), {cpu})


@contextlib.contextmanager
def _on_cpu(cpu: int | None):
    """Runs the block with the calling thread on ``cpu`` (None: anywhere). A simulator started
    in it inherits the CPU: ViZDoom's engine is a child process of the thread that starts it."""
    if cpu is None:
        yield
        return
    tid = threading.get_native_id()
    before = os.sched_getaffinity(tid)
    _pin(cpu)
    try:
        yield
    finally:
        os.sched_setaffinity(tid, before)


class _Block:
    """The envs of one worker. Used in-process too (``num_workers=0``).

    With ``threads``, the envs step at once: the allowed CPUs are shared out among the envs in
    contiguous groups, and each group steps in order on a thread of its own, pinned with its
    engines to its CPU. ViZDoom runs each game in an engine process and waits for it without the
    GIL, so the groups run at once. Pinning is for speed: on this project's 2-core VMs a step
    handed to an engine on the other CPU waits on a cross-CPU wake-up, and 8 engines stepped from
    8 unpinned threads ran at a third of the bare engine (``results/README.md``).
    ``pin=False`` gives that unpinned mode (one thread per env), for benchmarks; ``VectorEnv``
    turns ``pin`` off where the OS cannot pin. Results depend on
    neither: each env is stepped by one thread, in order.
    """

    def __init__(self, name, kwargs, seeds, obs_view, final_view, threads=False, pin=True):
        self.name, self.kwargs, self.seeds = name, kwargs, list(seeds)
        self.obs, self.final = obs_view, final_view
        self.envs = [_make(name, kwargs) for _ in seeds]
        self.rebuilds = 0
        self._pools, self.cpus = None, [None] * len(self.envs)
        if threads and len(self.envs) > 1:
            from concurrent.futures import ThreadPoolExecutor

            n = len(self.envs)
            # Unpinned: one group per env, on no CPU in particular.
            allowed = sorted(os.sched_getaffinity(0)) if pin else [None] * n
            n_groups = min(len(allowed), n)
            self._groups = [
                range(g * n // n_groups, (g + 1) * n // n_groups) for g in range(n_groups)
            ]
            cpus = [allowed[g * len(allowed) // n_groups] for g in range(n_groups)]
            self.cpus = [cpus[g] for g, group in enumerate(self._groups) for _ in group]
            self._pools = [
                ThreadPoolExecutor(
                    1, thread_name_prefix=f"envs{g}", initializer=_pin, initargs=(c,)
                )
                for g, c in enumerate(cpus)
            ]

    def reset(self, seeds=None):
        if seeds is not None:
            self.seeds = list(seeds)
        for i, (env, s) in enumerate(zip(self.envs, self.seeds, strict=True)):
            with _on_cpu(self.cpus[i]):  # the first reset starts the engine
                self.obs[i], _ = env.reset(seed=s)

    def _rebuild(self, i, err):
        try:
            self.envs[i].close()
        except Exception:  # the simulator is already gone
            pass
        self.rebuilds += 1
        self.envs[i] = _make(self.name, self.kwargs)
        # A fresh seed, derived from the original one, so a rebuilt env doesn't replay episodes.
        seed = _env_seeds(self.seeds[i] + self.rebuilds, 1)[0]
        with _on_cpu(self.cpus[i]):
            self.obs[i], _ = self.envs[i].reset(seed=seed)
        return f"env {i}: simulator died ({type(err).__name__}: {err}); rebuilt"

    def _step_one(self, i, a):
        """Steps env i; returns (reward, native, terminated, truncated, episode or None, error)."""
        env = self.envs[i]
        try:
            obs, r, te, tr, info = env.step(int(a))
        except ValueError:  # a bad action is the caller's error, not a dead simulator
            raise
        except Exception as err:  # noqa: BLE001 - any simulator failure
            return 0.0, 0.0, False, True, None, err
        episode = None
        if te or tr:
            self.final[i] = obs
            episode = info.get("episode", {})
            obs, _ = env.reset()
        self.obs[i] = obs
        return r, info.get("native_reward", r), te, tr, episode, None

    def start(self, actions):
        """Starts a step: on the thread pool it runs while the caller does other work."""
        k = len(self.envs)
        if len(actions) != k:
            raise ValueError(f"expected {k} actions, got {len(actions)}")
        if self._pools is None:
            return list(actions)
        run = lambda group: [self._step_one(i, actions[i]) for i in group]
        return [pool.submit(run, g) for pool, g in zip(self._pools, self._groups, strict=True)]

    def step(self, actions):
        return self.finish(self.start(actions))

    def finish(self, started):
        k = len(self.envs)
        if self._pools is None:
            results = [self._step_one(i, a) for i, a in enumerate(started)]
        else:  # the groups are contiguous: this is env order
            results = [r for f in started for r in f.result()]
        reward, native = np.zeros(k, np.float32), np.zeros(k, np.float32)
        term, trunc = np.zeros(k, bool), np.zeros(k, bool)
        episodes, errors = [], []
        for i, (r, nat, te, tr, episode, err) in enumerate(results):
            if err is not None:  # rebuilt here, in order, so seeds don't depend on thread timing
                self.final[i] = self.obs[i]
                errors.append(self._rebuild(i, err))
                trunc[i] = True
                continue
            reward[i], native[i], term[i], trunc[i] = r, nat, te, tr
            if episode is not None:
                episodes.append((i, episode))
        return reward, native, term, trunc, episodes, errors

    def close(self):
        for pool in self._pools or ():
            pool.shutdown(wait=True)
        for env in self.envs:
            env.close()


def child_setup(cpus: list[int], prefix: str) -> tempfile.TemporaryDirectory:
    """What a child process that steps simulators (a worker here, an actor in ``rollout``)
    does first. It takes a session of its own: a Ctrl-C at the terminal goes to the trainer,
    which saves and stops its children itself. It keeps to its share of the CPUs (``cpus``;
    none: all), which its engines inherit (see _Block on why). And it works in a private
    directory, returned: ViZDoom writes _vizdoom.ini and _vizdoom/ into it, and children
    creating the same folder at once race (seen: "Failed to create ./_vizdoom/")."""
    os.setsid()
    if cpus:
        os.sched_setaffinity(0, cpus)
    workdir = tempfile.TemporaryDirectory(prefix=prefix)
    os.chdir(workdir.name)
    return workdir


def reply(conn):
    """A child's ``(status, payload)``; EOFError, OSError or TimeoutError if it is gone."""
    if not conn.poll(_REPLY_TIMEOUT_S):
        raise TimeoutError(f"no reply in {_REPLY_TIMEOUT_S:.0f} s")
    return conn.recv()


def stop(proc) -> None:
    """Kills a child process that is still alive, and reaps it."""
    if proc.is_alive():
        proc.kill()
    proc.join(timeout=5)


def _worker(conn, shm_name, shape, lo, hi, name, kwargs, seeds, threads, cpus):
    workdir = child_setup(cpus, "vrbfn_worker_")
    shm = shared_memory.SharedMemory(name=shm_name)
    buf = block = None
    try:
        buf = np.ndarray((2, *shape), np.uint8, buffer=shm.buf)
        block = _Block(name, kwargs, seeds, buf[0, lo:hi], buf[1, lo:hi], threads, pin=bool(cpus))
        conn.send(("ok", None))
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                block.reset(arg)
                conn.send(("ok", None))
            elif cmd == "step":
                conn.send(("ok", block.step(arg)))
            elif cmd == "close":
                block.close()
                conn.send(("ok", None))
                break
    except (EOFError, KeyboardInterrupt):
        # The parent is gone (killed, or crashed): close the simulators rather than orphan them.
        if block is not None:
            block.close()
    except Exception as err:  # noqa: BLE001 - report it to the parent, which raises it
        report(conn, err)
    finally:
        del buf
        shm.close()
        workdir.cleanup()


class VectorEnv:
    """N copies of one env. ``step`` returns numpy batches; episodes reset on their last step.

    Args:
      name: a short name (``hgs``) or a registered id.
      num_envs: N.
      num_workers: worker processes (N must divide evenly); 0 steps everything in this process.
      seed: all env seeds derive from it (``np.random.SeedSequence``).
      env_seeds: the N per-env seeds themselves, in place of deriving them from ``seed`` (an
        actor process's share of a run's envs, ``rollout.ActorActing``).
      env_kwargs: keyword arguments for ``gymnasium.make`` (``obs_size``, ``frame_skip``, ...).
      threads: step each worker's envs at once on threads; by default on for the ViZDoom tasks
        (``envs.THREADED``), whose engines run outside the GIL. Results do not depend on it.
      pin: share the allowed CPUs out among the workers, or among the threads and their engines
        (see ``_Block``): faster on small machines. ``False`` leaves the scheduler to place them
        (kept for ``bench.envs``, to time what pinning gives). Results do not depend on it.

    ``step(actions)`` returns ``(obs, reward, terminated, truncated, info)`` with ``obs``
    uint8[N, H, W, 3] (the next step's start frames), float32[N] rewards, bool[N] flags, and
    ``info`` holding ``final_obs`` uint8[N, H, W, 3] (the real last frame, valid where an episode
    ended), ``native_reward`` float32[N] and ``episodes``: a list of ``(env_index, stats)``.
    """

    def __init__(
        self,
        name,
        num_envs,
        num_workers=0,
        seed=0,
        env_kwargs=None,
        start_method="forkserver",
        threads=None,
        pin=True,
        env_seeds=None,
    ):
        import vrbfn_jax.envs as envs

        envs.env_id(name)  # a clear error for an unknown name, before any process starts
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        if num_workers < 0 or (num_workers and num_envs % num_workers):
            raise ValueError(f"num_workers={num_workers} must be 0 or divide num_envs={num_envs}")
        self.name, self.kwargs = name, dict(env_kwargs or {})
        self.num_envs, self.num_workers = num_envs, num_workers
        self.threads = envs.short_name(name) in envs.THREADED if threads is None else bool(threads)
        self.pin = bool(pin) and _CAN_PIN
        self.single_observation_space, self.single_action_space = envs.spaces(name, self.kwargs)
        self.obs_shape = (num_envs, *self.single_observation_space.shape)
        self.seeds = _seeds(seed, env_seeds, num_envs)
        self.restarts = 0
        self._pending = None
        self._last_obs = np.zeros(self.obs_shape, np.uint8)
        if num_workers == 0:
            self._shm = None
            self._buf = np.zeros((2, *self.obs_shape), np.uint8)
            self._block = _Block(
                name, self.kwargs, self.seeds, self._buf[0], self._buf[1], self.threads, self.pin
            )
            return
        self._ctx = mp.get_context(start_method)
        size = int(np.prod((2, *self.obs_shape)))
        self._shm = shared_memory.SharedMemory(create=True, size=size)
        self._buf = np.ndarray((2, *self.obs_shape), np.uint8, buffer=self._shm.buf)
        self._per = num_envs // num_workers
        self._procs = [None] * num_workers
        self._conns = [None] * num_workers
        for w in range(num_workers):
            self._start_worker(w, self.seeds[w * self._per : (w + 1) * self._per])

    # -- workers --------------------------------------------------------------------------------

    def _start_worker(self, w, seeds):
        lo, hi = w * self._per, (w + 1) * self._per
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_worker,
            args=(
                child,
                self._shm.name,
                self.obs_shape,
                lo,
                hi,
                self.name,
                self.kwargs,
                seeds,
                self.threads,
                _share(sorted(os.sched_getaffinity(0)), w, self.num_workers) if self.pin else [],
            ),
            daemon=True,
        )
        proc.start()
        child.close()
        self._procs[w], self._conns[w] = proc, parent
        self._recv(w, restart=False)

    def _recv(self, w, restart=True):
        try:
            status, payload = reply(self._conns[w])
        except (EOFError, OSError, TimeoutError) as err:
            if not restart:
                raise RuntimeError(f"worker {w} failed to start: {err}") from None
            return self._restart(w, err)
        if status == "error":
            if payload.startswith("ValueError"):
                raise ValueError(payload.splitlines()[0].removeprefix("ValueError: "))
            if not restart:
                raise RuntimeError(f"worker {w} failed: {payload}")
            return self._restart(w, RuntimeError(payload.splitlines()[0]))
        return payload

    def _restart(self, w, err):
        """Replaces a dead worker; its episodes in flight end as truncated."""
        self.restarts += 1
        warnings.warn(f"vector env: worker {w} died ({err}); restarting it", stacklevel=3)
        stop(self._procs[w])
        lo, hi = w * self._per, (w + 1) * self._per
        self._buf[1, lo:hi] = self._last_obs[lo:hi]
        seeds = _env_seeds(self.seeds[lo] + self.restarts, self._per)
        self._start_worker(w, seeds)
        self._conns[w].send(("reset", None))
        self._recv(w, restart=False)
        k = self._per
        zeros = np.zeros(k, np.float32)
        return zeros, zeros.copy(), np.zeros(k, bool), np.ones(k, bool), [], []

    # -- API ------------------------------------------------------------------------------------

    def reset(self, seed=None, env_seeds=None) -> np.ndarray:
        """Resets every env with its seed. With ``seed`` (an int or a sequence of ints), the
        per-env seeds are first derived from it anew; ``env_seeds`` gives them directly."""
        seeds = None
        if seed is not None or env_seeds is not None:
            self.seeds = seeds = _seeds(seed, env_seeds, self.num_envs)
        if self.num_workers == 0:
            self._block.reset(seeds)
        else:
            for w, conn in enumerate(self._conns):
                part = None if seeds is None else seeds[w * self._per : (w + 1) * self._per]
                conn.send(("reset", part))
            for w in range(self.num_workers):
                self._recv(w, restart=False)
        self._last_obs = self._buf[0].copy()
        return self._last_obs.copy()

    def _check_actions(self, actions) -> np.ndarray:
        actions = np.asarray(actions)
        n = self.single_action_space.n
        if actions.shape != (self.num_envs,):
            raise ValueError(f"actions must have shape ({self.num_envs},), got {actions.shape}")
        if not np.issubdtype(actions.dtype, np.integer) or actions.min() < 0 or actions.max() >= n:
            raise ValueError(
                f"actions must be integers in [0, {n}) for Discrete({n}), got {actions.tolist()}"
            )
        return actions.astype(np.int64)

    def step_async(self, actions):
        actions = self._check_actions(actions)
        if self.num_workers == 0:
            self._pending = self._block.start(actions)
            return
        for w, conn in enumerate(self._conns):
            try:
                conn.send(("step", actions[w * self._per : (w + 1) * self._per]))
            except OSError:
                pass  # the worker is dead; _recv restarts it
        self._pending = True

    def step_wait(self):
        if self._pending is None:
            raise RuntimeError("step_wait() without step_async()")
        if self.num_workers == 0:
            parts = [self._block.finish(self._pending)]
        else:
            parts = [self._recv(w) for w in range(self.num_workers)]
        self._pending = None
        reward = np.concatenate([p[0] for p in parts])
        native = np.concatenate([p[1] for p in parts])
        term = np.concatenate([p[2] for p in parts])
        trunc = np.concatenate([p[3] for p in parts])
        per = self._per if self.num_workers else self.num_envs
        episodes = [(w * per + i, ep) for w, p in enumerate(parts) for i, ep in p[4]]
        errors = [e for p in parts for e in p[5]]  # simulators rebuilt inside their block
        self.restarts += len(errors)
        for e in errors:
            warnings.warn(f"vector env: {e}", stacklevel=2)
        obs = self._buf[0].copy()
        info = {
            "final_obs": self._buf[1].copy(),
            "native_reward": native,
            "episodes": episodes,
            "restarts": self.restarts,
        }
        self._last_obs = obs
        return obs, reward, term, trunc, info

    def step(self, actions):
        self.step_async(actions)
        return self.step_wait()

    def close(self):
        if self.num_workers == 0:
            self._block.close()
            return
        for w, conn in enumerate(self._conns):
            try:
                conn.send(("close", None))
                conn.poll(10) and conn.recv()
            except (OSError, EOFError):
                pass
            self._procs[w].join(timeout=5)
            stop(self._procs[w])
        self._shm.close()
        self._shm.unlink()
        self._shm = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
