"""The paper's three ViZDoom scenarios as gymnasium envs, headless.

Rules (paper, section 4.1): frame skip 4, 160x120 RGB24 rendering with the status bar (HUD)
drawn, bilinear resize to 64x64, the paper's rewards for training, the scenario's own
("native") reward in ``info["native_reward"]``. ``terminated`` is true only on death (dtc,
hgs) or on reaching the vest (mwh); the 2100-tic limit gives ``truncated`` with the real last
frame. ViZDoom's own timeout is switched off and steps are counted here, because the engine
reports a timeout as a finished episode with no frame.

The HUD: the scenarios' own configs switch it off, but the paper says of hgs that the agent's
life is "difficult to obtain on the screen" (section 6), which reads as drawn but small. With it
off, hgs's health is invisible and PPO stays at random level; with it on, it reaches the paper's
score (``results/README.md``). ``render_hud=False`` gives the scenarios' own rendering.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading

import numpy as np

from vrbfn_jax.envs import reaper
from vrbfn_jax.envs.image import resize_bilinear
from vrbfn_jax.extras import needed

with needed("envs", __name__):
    import gymnasium as gym
    import vizdoom as vzd

TIME_LIMIT_TICS = 2100


@dataclasses.dataclass(frozen=True)
class Scenario:
    cfg: str
    buttons: tuple[str, ...]
    kind: str  # "kills", "survive" or "reach": which paper reward applies


SCENARIOS = {
    "dtc": Scenario("defend_the_center", ("TURN_LEFT", "TURN_RIGHT", "ATTACK"), "kills"),
    "hgs": Scenario(
        "health_gathering_supreme", ("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD"), "survive"
    ),
    "mwh": Scenario(
        "my_way_home",
        ("TURN_LEFT", "TURN_RIGHT", "MOVE_FORWARD", "MOVE_LEFT", "MOVE_RIGHT"),
        "reach",
    ),
}

RESOLUTIONS = {
    (160, 120): vzd.ScreenResolution.RES_160X120,
    (320, 240): vzd.ScreenResolution.RES_320X240,
    (640, 480): vzd.ScreenResolution.RES_640X480,
}


def parse_resolution(res) -> tuple[int, int]:
    """'160x120' or (160, 120) -> (160, 120), checked against what ViZDoom renders."""
    if isinstance(res, str):
        try:
            w, h = (int(v) for v in res.lower().split("x"))
        except ValueError:
            raise ValueError(f"render_resolution {res!r} is not WIDTHxHEIGHT") from None
        res = (w, h)
    res = tuple(int(v) for v in res)
    if res not in RESOLUTIONS:
        allowed = ", ".join(f"{w}x{h}" for w, h in RESOLUTIONS)
        raise ValueError(f"render_resolution {res[0]}x{res[1]} not supported; allowed: {allowed}")
    return res


@contextlib.contextmanager
def _terminal_interrupts_ignored():
    """Starts the engine process with SIGINT ignored (the setting is inherited across exec).

    A Ctrl-C at the terminal goes to the whole foreground process group, engines included.
    The trainer handles it (it saves a checkpoint and stops); the engines must not die of it.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may change signal handlers
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def new_game(scenario: Scenario, resolution=(160, 120), render_hud: bool = True) -> vzd.DoomGame:
    """A started, headless ``DoomGame`` with this module's rules (see its docstring): what
    :class:`DoomEnv` steps, and what the benchmarks' bare-engine loop steps too."""
    game = vzd.DoomGame()
    game.load_config(os.path.join(vzd.scenarios_path, f"{scenario.cfg}.cfg"))
    game.set_window_visible(False)
    game.set_sound_enabled(False)
    game.set_screen_format(vzd.ScreenFormat.RGB24)
    game.set_screen_resolution(RESOLUTIONS[tuple(resolution)])
    game.set_render_hud(render_hud)
    game.set_episode_timeout(0)  # we count steps ourselves; see the module docstring
    game.set_available_buttons([getattr(vzd.Button, b) for b in scenario.buttons])
    game.set_available_game_variables([vzd.GameVariable.KILLCOUNT])
    game.set_mode(vzd.Mode.PLAYER)
    # The engine is a child process: the watchdog kills it if this process dies unclosed.
    with _terminal_interrupts_ignored(), reaper.adopting("vizdoom"):
        game.init()
    return game


class DoomEnv(gym.Env):
    """One ViZDoom scenario. Observations uint8[obs_size, obs_size, 3]; Discrete(1 + buttons).

    Action 0 is the empty action; action k >= 1 presses button k-1 (the paper's action sets).

    Info on every step: ``native_reward`` (the scenario's own reward), ``tics``. At an episode's
    end, ``info["episode"]`` holds ``return`` (paper reward), ``native_return``, ``length``
    (agent steps) and ``tics``. On a terminal step the observation is the last frame the engine
    rendered (ViZDoom renders none after death or the goal), never an all-zero image.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        scenario: str = "hgs",
        obs_size: int = 64,
        render_resolution="160x120",
        frame_skip: int = 4,
        render_mode: str | None = None,
        render_hud: bool = True,
    ):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; allowed: {sorted(SCENARIOS)}")
        if isinstance(obs_size, bool) or not isinstance(obs_size, int) or obs_size < 8:
            raise ValueError(f"obs_size must be an int >= 8, got {obs_size!r}")
        if isinstance(frame_skip, bool) or not isinstance(frame_skip, int) or frame_skip < 1:
            raise ValueError(f"frame_skip must be an int >= 1, got {frame_skip!r}")
        self.scenario = SCENARIOS[scenario]
        self.obs_size = obs_size
        self.resolution = parse_resolution(render_resolution)
        self.frame_skip = frame_skip
        if not isinstance(render_hud, bool):
            raise ValueError(f"render_hud must be a bool, got {render_hud!r}")
        self.render_hud = render_hud
        self.render_mode = render_mode
        self.max_steps = -(-TIME_LIMIT_TICS // frame_skip)  # 525 at frame skip 4
        n_buttons = len(self.scenario.buttons)
        self.action_space = gym.spaces.Discrete(1 + n_buttons)
        self.observation_space = gym.spaces.Box(0, 255, (obs_size, obs_size, 3), np.uint8)
        self._actions = [[0] * n_buttons] + [
            [int(i == k) for i in range(n_buttons)] for k in range(n_buttons)
        ]
        self._game: vzd.DoomGame | None = None
        self._frame = np.zeros(self.observation_space.shape, np.uint8)

    # -- engine ---------------------------------------------------------------------------------

    def _start(self):
        self._game = new_game(self.scenario, self.resolution, self.render_hud)

    def _observe(self) -> np.ndarray:
        state = self._game.get_state()
        if state is not None:
            self._frame = resize_bilinear(state.screen_buffer, self.obs_size)
        return self._frame

    # -- gymnasium API --------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if self._game is None:
            self._start()
        # Each episode's map seed comes from the env's generator, so reset(seed=s) fixes the
        # whole sequence of episodes that follows.
        self._game.set_seed(int(self.np_random.integers(0, 2**31 - 1)))
        self._game.new_episode()
        self._steps = 0
        self._kills = 0.0
        self._return = 0.0
        self._native_return = 0.0
        return self._observe().copy(), {"native_reward": 0.0, "tics": 0}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(
                f"action {action!r} outside the action space Discrete({self.action_space.n})"
            )
        if self._game is None:
            raise RuntimeError("step() called before reset()")
        game = self._game
        native = float(game.make_action(self._actions[int(action)], self.frame_skip))
        self._steps += 1
        finished = game.is_episode_finished()
        dead = game.is_player_dead()
        obs = self._observe()
        kind = self.scenario.kind
        if kind == "kills":
            kills = game.get_game_variable(vzd.GameVariable.KILLCOUNT)
            reward = (kills - self._kills) / 20.0 - (1.0 if dead else 0.0)
            self._kills = kills
            terminated = dead
        elif kind == "survive":
            reward = -1.0 if dead else 1.0 / 500.0
            terminated = dead
        else:  # reach
            reached = finished and not dead
            reward = 1.0 if reached else -1.0 / 500.0
            terminated = reached
        truncated = not terminated and self._steps >= self.max_steps
        if finished and not terminated and not truncated:
            truncated = True  # an engine-side end we do not model (should not happen)
        self._return += reward
        self._native_return += native
        tics = game.get_episode_time() - game.get_episode_start_time()  # the agent's tics
        info = {"native_reward": native, "tics": int(tics)}
        if terminated or truncated:
            info["episode"] = {
                "return": self._return,
                "native_return": self._native_return,
                "length": self._steps,
                "tics": int(tics),
            }
        return obs.copy(), reward, bool(terminated), bool(truncated), info

    def render(self):
        return self._frame.copy()

    def close(self):
        if self._game is not None:
            self._game.close()
            self._game = None
