"""Env contract tests for the five tasks, and the vector env."""

import os
import signal
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import vrbfn_jax.envs as envs
from vrbfn_jax.envs import reaper, vector
from vrbfn_jax.envs.vector import VectorEnv

ACTIONS = {"dtc": 4, "hgs": 4, "mwh": 6, "loc": 9, "reach": 25}
STEP_REWARDS = {  # the paper's rewards, other than the end-of-episode ones
    "dtc": lambda r: np.isclose(r % 0.05, 0) or np.isclose(r % 0.05, 0.05) or r == -1.0,
    "hgs": lambda r: r in (1 / 500, -1.0),
    "mwh": lambda r: r in (-1 / 500, 1.0),
    "loc": lambda r: r in (-0.01, 1.0),
    "reach": lambda r: r in (-0.02, 1.0),
}


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # vizdoom writes _vizdoom.ini into the working directory


def _rollout(env, seed, n, action_seed=0):
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(action_seed)
    out = [obs]
    for _ in range(n):
        obs, r, te, tr, info = env.step(int(rng.integers(env.action_space.n)))
        out.append(obs)
        if te or tr:
            obs, _ = env.reset()
            out.append(obs)
    return np.stack(out)


@pytest.mark.parametrize("name", list(ACTIONS))
def test_contract(name):
    env = gym.make(envs.ENV_IDS[name])
    assert env.action_space == gym.spaces.Discrete(ACTIONS[name])
    assert env.observation_space.shape == (64, 64, 3)
    assert env.observation_space.dtype == np.uint8
    obs, info = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and obs.any()
    rng = np.random.default_rng(0)
    for _ in range(60):
        obs, r, te, tr, info = env.step(int(rng.integers(env.action_space.n)))
        assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
        assert obs.any(), "an all-zero frame"
        assert isinstance(te, bool) and isinstance(tr, bool) and not (te and tr)
        assert "native_reward" in info
        assert STEP_REWARDS[name](r), r
        if te or tr:
            assert {"return", "native_return", "length"} <= set(info["episode"])
            env.reset()
    env.close()


@pytest.mark.parametrize("name", list(ACTIONS))
def test_determinism_under_seed(name):
    env = envs.make(name)
    a = _rollout(env, seed=3, n=40)
    b = _rollout(env, seed=3, n=40)
    c = _rollout(env, seed=4, n=40)
    env.close()
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    "name, action, limit", [("mwh", 0, 525), ("loc", 4, 100), ("reach", 0, 200)]
)
def test_time_limit_truncates_with_real_frame(name, action, limit):
    # mwh: standing still never finds the vest; loc: action 4 = (0, 0) never moves the camera
    # (and a start is never centred); reach: doing nothing never touches the cube.
    env = envs.make(name)
    env.reset(seed=0)
    for t in range(limit):
        obs, r, te, tr, info = env.step(action)
        assert not te
        assert tr == (t == limit - 1)
    assert obs.any() and info["episode"]["length"] == limit
    if name == "mwh":
        assert info["episode"]["tics"] == 2100
    env.close()


def test_death_terminates_hgs():
    env = envs.make("hgs")
    env.reset(seed=0)
    for _ in range(525):
        obs, r, te, tr, info = env.step(0)  # standing still on the acid floor dies
        if te or tr:
            break
    assert te and not tr and r == -1.0 and obs.any()
    # Native return (the paper's Table 1): tics alive, less the scenario's death penalty of 100.
    assert info["episode"]["native_return"] == pytest.approx(info["episode"]["tics"] - 101, abs=4)
    env.close()


def test_options_and_bad_input():
    env = envs.make("hgs", obs_size=128, render_resolution="320x240", frame_skip=2)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (128, 128, 3) and env.unwrapped.max_steps == 1050
    with pytest.raises(ValueError, match=r"outside the action space Discrete\(4\)"):
        env.step(7)
    env.close()
    with pytest.raises(ValueError, match="obs_size must be an int >= 8"):
        envs.make("hgs", obs_size=4)
    with pytest.raises(ValueError, match="obs_size must be an int >= 8"):
        envs.make("loc", obs_size=4)
    with pytest.raises(ValueError, match="render_resolution 100x100 not supported; allowed"):
        envs.make("mwh", render_resolution="100x100")
    with pytest.raises(ValueError, match="unknown env 'pong'; allowed: dtc, hgs"):
        envs.make("pong")


def test_render_hud_draws_the_status_bar():
    frames = {}
    for hud in (False, True):
        env = envs.make("hgs", render_hud=hud)
        frames[hud], _ = env.reset(seed=0)
        env.close()
    diff = np.abs(frames[True].astype(int) - frames[False].astype(int)).sum(axis=(1, 2))
    bar = 64 * 32 // 200  # Doom's status bar: the bottom 32 of 200 rows
    # The view above it shrinks a little to make room, so it changes too, but less.
    assert diff[-bar:].mean() > 2 * diff[:-bar].mean(), "no status bar in the bottom rows"
    with pytest.raises(ValueError, match="render_hud must be a bool"):
        envs.make("hgs", render_hud="yes")


@pytest.mark.parametrize(
    ("workers", "threads", "pin"),
    [(0, False, True), (0, True, True), (0, True, False), (2, False, True), (2, True, True)],
)
def test_vector_env_matches_single_envs(workers, threads, pin):
    """Stepped in order or at once from threads (pinned to CPUs or not), in this process or in
    workers: the same episodes as single envs with the same seeds, step for step."""
    n, steps = 4, 150
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, (steps, n))
    with VectorEnv("hgs", n, num_workers=workers, seed=7, threads=threads, pin=pin) as venv:
        assert venv.threads is threads
        first = venv.reset()
        vec = [venv.step(a) for a in actions]
    singles = [envs.make("hgs") for _ in range(n)]
    for i, (env, s) in enumerate(zip(singles, venv.seeds, strict=True)):
        obs, _ = env.reset(seed=s)
        np.testing.assert_array_equal(first[i], obs)
        for t in range(steps):
            obs, r, te, tr, info = env.step(int(actions[t, i]))
            v_obs, v_r, v_te, v_tr, v_info = vec[t]
            assert (v_r[i], v_te[i], v_tr[i]) == (np.float32(r), te, tr)
            if te or tr:
                np.testing.assert_array_equal(v_info["final_obs"][i], obs)
                assert any(j == i for j, _ in v_info["episodes"])
                obs, _ = env.reset()
            np.testing.assert_array_equal(v_obs[i], obs)
        env.close()
    assert any(v[2].any() for v in vec), "no episode ended: the test checks nothing at resets"


def test_share_splits_cpus_in_contiguous_parts():
    assert [vector._share([0, 1], i, 2) for i in range(2)] == [[0], [1]]
    assert [vector._share([0, 1, 2, 3], i, 2) for i in range(2)] == [[0, 1], [2, 3]]
    assert [vector._share([0, 1], i, 4) for i in range(4)] == [[0], [0], [1], [1]]
    assert [vector._share([5], i, 3) for i in range(3)] == [[5], [5], [5]]


@pytest.mark.parametrize("one_cpu", [False, True])
def test_threaded_envs_run_pinned_with_their_engines(one_cpu):
    """Threaded stepping shares the allowed CPUs out among the envs: each engine runs on one
    CPU, and the engines are spread over all of them (or all on one, in a process allowed one).
    The CPU mask of the calling thread is what it was."""
    before = os.sched_getaffinity(0)
    allowed = {min(before)} if one_cpu else before
    os.sched_setaffinity(0, allowed)
    try:
        old = set(reaper.children("vizdoom"))
        with VectorEnv("hgs", 4, seed=0, threads=True) as venv:
            venv.reset()
            venv.step(np.zeros(4, np.int64))
            assert os.sched_getaffinity(0) == allowed
            engines = [p for p in reaper.children("vizdoom") if p not in old]
            cpus = [frozenset(os.sched_getaffinity(p)) for p in engines]
            assert len(engines) == 4 and all(len(c) == 1 for c in cpus)
            used = set().union(*cpus)
            assert used <= allowed and len(used) == min(len(allowed), 4)
            assert sorted(venv._block.cpus) == venv._block.cpus  # contiguous groups
    finally:
        os.sched_setaffinity(0, before)


def test_without_cpu_affinity_the_envs_run_unpinned(monkeypatch):
    """Where the OS has no affinity call (not Linux), pinning is off, silently."""
    monkeypatch.setattr(vector, "_CAN_PIN", False)
    with VectorEnv("hgs", 2, seed=0, threads=True) as venv:
        assert not venv.pin and venv._block.cpus == [None, None]
        venv.reset()
        venv.step(np.zeros(2, np.int64))


def test_simulators_survive_a_terminal_ctrl_c():
    """A Ctrl-C at the terminal reaches the engine processes too (they share the trainer's
    process group when envs step in-process); they ignore it, and the env steps on."""
    psutil = pytest.importorskip("psutil")
    before = {p.pid for p in psutil.Process().children()}
    env = envs.make("hgs")
    env.reset(seed=0)
    sims = [p for p in psutil.Process().children() if p.pid not in before]
    assert sims and all("vizdoom" in p.name().lower() for p in sims)
    for p in sims:
        p.send_signal(signal.SIGINT)
    time.sleep(0.3)
    for _ in range(20):
        _, _, te, tr, _ = env.step(3)
        if te or tr:
            env.reset()
    assert all(p.is_running() and p.status() != psutil.STATUS_ZOMBIE for p in sims)
    env.close()


def test_vector_env_restarts_killed_simulator():
    psutil = pytest.importorskip("psutil")
    with VectorEnv("hgs", 4, num_workers=2, seed=0) as venv:
        venv.reset()
        venv.step(np.zeros(4, int))
        kids = [c for p in venv._procs for c in psutil.Process(p.pid).children(recursive=True)]
        doom = [c for c in kids if "vizdoom" in c.name().lower()]
        assert doom, [c.name() for c in kids]
        doom[0].kill()
        time.sleep(0.2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            hit = False
            for _ in range(3):
                obs, r, te, tr, info = venv.step(np.zeros(4, int))
                hit |= bool(tr.any())
        assert hit and info["restarts"] == 1
        assert any("simulator died" in str(w.message) for w in caught)
        assert obs.any(axis=(1, 2, 3)).all()
        # It goes on stepping normally afterwards.
        obs, *_ = venv.step(np.ones(4, int))
        assert obs.shape == (4, 64, 64, 3)


def test_vector_env_restarts_killed_worker():
    with VectorEnv("loc", 4, num_workers=2, seed=0) as venv:
        venv.reset()
        os.kill(venv._procs[1].pid, 9)
        venv._procs[1].join()
        with pytest.warns(UserWarning, match="worker 1 died"):
            obs, r, te, tr, info = venv.step(np.full(4, 4))
        np.testing.assert_array_equal(tr, [False, False, True, True])
        assert info["restarts"] == 1 and obs.any(axis=(1, 2, 3)).all()


def test_vector_env_bad_input():
    with pytest.raises(ValueError, match="unknown env 'nope'"):
        VectorEnv("nope", 2)
    with pytest.raises(ValueError, match="must be 0 or divide num_envs=3"):
        VectorEnv("loc", 3, num_workers=2)
    with VectorEnv("loc", 2) as venv:
        venv.reset()
        with pytest.raises(ValueError, match=r"integers in \[0, 9\)"):
            venv.step(np.array([0, 9]))
        with pytest.raises(ValueError, match=r"shape \(2,\)"):
            venv.step(np.array([0, 1, 2]))


def _arm_near_cube(env, rng):
    """Joint angles that put the gripper a little above the cube: the arm fills the view."""
    import pybullet as pb

    u = env.unwrapped
    target = u._cube_pos + rng.uniform([-0.1, -0.1, 0.0], [0.1, 0.1, 0.3])
    return pb.calculateInverseKinematics(
        u._kuka, u._tips[0], target.tolist(), physicsClientId=u._client
    )


def _physics(env) -> tuple:
    import pybullet as pb

    u = env.unwrapped
    if not hasattr(u, "_kuka"):
        return tuple(u._target)
    states = pb.getJointStates(u._kuka, u._joints, physicsClientId=u._client)
    return tuple(s[:2] for s in states), tuple(u._effector())


@pytest.mark.parametrize("name", ["loc", "reach"])
def test_fast_render_draws_the_same_pictures_and_physics(name):
    """The layered renderer against drawing the physics client itself: the same frames on the
    same states (random actions, and for reach arm poses that fill the view), and the
    physics, rewards and ends bit-identical."""
    import pybullet as pb

    full, fast = (envs.make(name, fast_render=f) for f in (False, True))
    diffs, culled, arm_seen = [], 0, 0
    rng = np.random.default_rng(0)
    for ep in range(2):
        frames = [e.reset(seed=ep)[0] for e in (full, fast)]
        for _ in range(40):
            diffs.append(np.abs(frames[0].astype(int) - frames[1].astype(int)).max(-1))
            a = int(rng.integers(full.action_space.n))
            (o1, *r1), (o2, *r2) = full.step(a), fast.step(a)
            assert r1[:3] == r2[:3] and _physics(full) == _physics(fast)
            assert r1[3].get("distance") == r2[3].get("distance")
            frames = [o1, o2]
            if name == "reach":
                culled += not any(fast.unwrapped._shown.values())
            if r1[1] or r1[2]:
                break
    if name == "reach":
        for _ in range(12):
            q = _arm_near_cube(full, rng)
            for e in (full, fast):
                u = e.unwrapped
                for j, v in zip(u._joints, q, strict=True):
                    pb.resetJointState(u._kuka, j, v, physicsClientId=u._client)
                u._observe()
            diffs.append(np.abs(full.render().astype(int) - fast.render().astype(int)).max(-1))
            arm_seen += not np.array_equal(
                fast.render(), next(iter(fast.unwrapped._layers.values()))[0]
            )
        assert culled > 0 and arm_seen > 6  # both paths of the fast renderer were exercised
    d = np.stack(diffs)
    assert d.mean() <= 0.05 and np.percentile(d, 99) == 0, (d.mean(), d.max())
    full.close()
    fast.close()
    with pytest.raises(ValueError, match="fast_render must be True or False"):
        envs.make(name, fast_render="yes")
