"""The paper's two PyBullet tasks (section 4.2), built from its description with pybullet_data.

Both render with the CPU TinyRenderer (no GUI, no OpenGL) at ``obs_size`` x ``obs_size``.
TinyRenderer's cost is per covered pixel (the textured floor and table fill most of a frame) and
per triangle (the arm's visual meshes have about 15k, drawn even when out of view), not per
object. So by default (``fast_render=True``) a frame is drawn as two layers in render-only
clients and composited by depth: the scenery that never moves under a given camera, drawn once
and cached, and the moving part (loc: the cube; reach: the arm, posed from the physics client),
drawn only when its bounding box meets the view. Physics runs in its own client, untouched, so
it is bit-identical either way; ``fast_render=False`` draws the physics client itself, as before.
Where the paper is silent, the choices are the constants in :data:`SCENE` below, in one place:

- Localization: a white 5 cm cube on a 1.5 x 1.0 m table; a camera at a fixed eye point pans by
  moving its target point on the table plane by {-0.1, 0, +0.1} in x and y (9 actions; action
  ``3*ix + iy``, with index 0, 1, 2 meaning -0.1, 0, +0.1). The target starts at the table centre
  and the cube is placed where the start view shows it. The cube is centred when the target is
  within 0.05 of it in both x and y (the 0.1 grid always has such a point): reward +1 and
  ``terminated``. Otherwise -0.01. Truncated after 100 steps.
- Reaching: a Kuka iiwa with gripper (12 movable joints) beside the table; the camera looks at a
  randomly placed cube from behind and above it, so the upright start pose is out of view. Action
  0 does nothing; action 1 + 2j (2 + 2j) moves joint j by +0.1 (-0.1) rad in position control.
  Reaching: the midpoint of the two finger tips within 0.08 m of the cube centre: reward +1 and
  ``terminated``. Otherwise -0.02. Truncated after 200 steps.
"""

from __future__ import annotations

import numpy as np

from vrbfn_jax.extras import needed

with needed("envs", __name__):
    import gymnasium as gym
    import pybullet as pb
    import pybullet_data

SCENE = {
    "table_pos": (1.0, 0.0, 0.0),  # table.urdf top: 1.5 x 1.0 m at z = 0.626
    "table_z": 0.626,
    "cube_z": 0.65,
    "cube_x": (0.6, 1.4),  # localization: inside the start view
    "cube_y": (-0.35, 0.35),
    "fov": 60.0,
    # Localization camera
    "loc_eye": (1.0, -0.6, 1.3),
    "loc_target_start": (1.0, 0.0),
    "loc_target_x": (0.3, 1.7),
    "loc_target_y": (-0.6, 0.6),
    "loc_step": 0.1,
    "loc_tolerance": 0.05,
    "loc_max_steps": 100,
    # Reaching
    "reach_cube_x": (0.45, 0.75),
    "reach_cube_y": (-0.3, 0.3),
    "reach_eye_offset": (-0.3, 0.0, 0.35),  # from the cube: behind it (arm side) and above
    "reach_step": 0.1,
    "reach_tolerance": 0.08,
    "reach_substeps": 12,  # 240 Hz physics: 0.05 s per action
    "reach_max_steps": 200,
}

_RENDER_FLAGS = pb.ER_NO_SEGMENTATION_MASK
# Added to the arm's collision boxes before the view test: its visual meshes lie within them.
_CULL_MARGIN = 0.05


def _new_client() -> int:
    c = pb.connect(pb.DIRECT)
    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
    return c


def _load_scenery(c: int) -> None:
    pb.loadURDF("plane.urdf", physicsClientId=c)
    pb.loadURDF("table/table.urdf", SCENE["table_pos"], physicsClientId=c)


def _load_cube(c: int) -> int:
    cube = pb.loadURDF("cube_small.urdf", [1.0, 0.0, SCENE["cube_z"]], physicsClientId=c)
    pb.changeVisualShape(cube, -1, rgbaColor=[1, 1, 1, 1], textureUniqueId=-1, physicsClientId=c)
    return cube


def _draw(c: int, size: int, view, proj) -> tuple[np.ndarray, np.ndarray]:
    """One TinyRenderer frame of client ``c``: uint8[size, size, 3] and its depth buffer."""
    _, _, rgba, depth, _ = pb.getCameraImage(
        size,
        size,
        view,
        proj,
        shadow=0,
        renderer=pb.ER_TINY_RENDERER,
        flags=_RENDER_FLAGS,
        physicsClientId=c,
    )
    rgb = np.asarray(rgba, np.uint8).reshape(size, size, 4)[..., :3].copy()
    return rgb, np.asarray(depth, np.float32).reshape(size, size)


def _composite(back: tuple, front: tuple) -> np.ndarray:
    """The nearer of two layers per pixel, as one z-buffered frame of both would be."""
    return np.where((front[1] < back[1])[..., None], front[0], back[0])


def _in_view(lo: np.ndarray, hi: np.ndarray, view, proj) -> np.ndarray:
    """Whether each box ``[lo[i], hi[i]]`` (float[N, 3]) may meet the view frustum: bool[N],
    False where all 8 corners lie beyond one clip plane (each plane is linear in homogeneous
    coordinates, so that is exact for a box behind the camera too)."""
    m = np.asarray(proj, np.float64).reshape(4, 4).T @ np.asarray(view, np.float64).reshape(4, 4).T
    pick = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T  # [8, 3]
    corners = np.where(pick[None], hi[:, None], lo[:, None])  # [N, 8, 3]
    x, y, z, w = np.moveaxis(corners @ m[:, :3].T + m[:, 3], -1, 0)  # each [N, 8]
    outside = [np.all(p < 0, axis=1) for p in (w - x, w + x, w - y, w + y, w - z, w + z)]
    return ~np.any(outside, axis=0)


class _BulletEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, obs_size: int = 64, render_mode: str | None = None, fast_render=True):
        if isinstance(obs_size, bool) or not isinstance(obs_size, int) or obs_size < 8:
            raise ValueError(f"obs_size must be an int >= 8, got {obs_size!r}")
        if not isinstance(fast_render, bool):
            raise ValueError(f"fast_render must be True or False, got {fast_render!r}")
        self.obs_size = obs_size
        self.render_mode = render_mode
        self.fast_render = fast_render
        self.observation_space = gym.spaces.Box(0, 255, (obs_size, obs_size, 3), np.uint8)
        self._client = None
        self._clients: list[int] = []
        self._proj = pb.computeProjectionMatrixFOV(SCENE["fov"], 1.0, 0.05, 5.0)
        self._layers: dict = {}  # static layer key -> (rgb, depth)

    def _connect(self):
        self._client = _new_client()
        self._clients = [self._client]
        _load_scenery(self._client)
        self._cube = _load_cube(self._client)
        if self.fast_render:
            self._static, self._moving = _new_client(), _new_client()
            self._clients += [self._static, self._moving]

    def _render(self, eye, target) -> np.ndarray:
        view = pb.computeViewMatrix(eye, target, [0, 0, 1])
        if not self.fast_render:
            return _draw(self._client, self.obs_size, view, self._proj)[0]
        key = self._key = self._layer_key(target)  # the scenery layer under this frame
        if key not in self._layers:
            self._layers[key] = _draw(self._static, self.obs_size, view, self._proj)
        back = self._layers[key]
        if not self._moving_in_view(view):
            return back[0].copy()
        return _composite(back, _draw(self._moving, self.obs_size, view, self._proj))

    def _check_action(self, action):
        if not self.action_space.contains(action):
            raise ValueError(
                f"action {action!r} outside the action space Discrete({self.action_space.n})"
            )

    def _finish(self, reward, terminated, info):
        self._steps += 1
        self._return += reward
        truncated = not terminated and self._steps >= self._max_steps
        info = {"native_reward": reward, **info}
        if terminated or truncated:
            info["episode"] = {
                "return": self._return,
                "native_return": self._return,
                "length": self._steps,
                "success": bool(terminated),
            }
        return self._obs.copy(), float(reward), bool(terminated), bool(truncated), info

    def render(self):
        return self._obs.copy()

    def _layer_key(self, target):
        """The scenery layer's cache key: the camera target (the eye follows from it)."""
        return tuple(target)

    def _moving_in_view(self, view) -> bool:
        return True

    def close(self):
        for c in self._clients:
            pb.disconnect(c)
        self._clients, self._client = [], None


class LocalizationEnv(_BulletEnv):
    """Centre a pan camera on a white cube. uint8[64, 64, 3] frames, Discrete(9)."""

    def __init__(self, obs_size: int = 64, render_mode: str | None = None, fast_render=True):
        super().__init__(obs_size, render_mode, fast_render)
        self.action_space = gym.spaces.Discrete(9)
        self._max_steps = SCENE["loc_max_steps"]

    def _connect(self):
        super()._connect()
        if self.fast_render:
            # Floor and table under each camera target (a 0.1 grid: at most 15 x 13 of them)
            # are drawn once; only the cube is drawn every step.
            _load_scenery(self._static)
            self._moving_cube = _load_cube(self._moving)

    def _observe(self):
        tz = SCENE["table_z"]
        self._obs = self._render(SCENE["loc_eye"], [*self._target, tz])

    def _cubes(self):
        yield self._client, self._cube
        if self.fast_render:
            yield self._moving, self._moving_cube

    def _centred(self) -> bool:
        return bool(np.all(np.abs(self._target - self._cube_xy) <= SCENE["loc_tolerance"] + 1e-9))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self._client is None:
            self._connect()
        self._target = np.array(SCENE["loc_target_start"], np.float64)
        while True:  # never start already centred
            self._cube_xy = np.array(
                [self.np_random.uniform(*SCENE["cube_x"]), self.np_random.uniform(*SCENE["cube_y"])]
            )
            if not self._centred():
                break
        for c, cube in self._cubes():
            pb.resetBasePositionAndOrientation(
                cube, [*self._cube_xy, SCENE["cube_z"]], [0, 0, 0, 1], physicsClientId=c
            )
        self._steps, self._return = 0, 0.0
        self._observe()
        return self._obs.copy(), {"native_reward": 0.0}

    def step(self, action):
        self._check_action(action)
        dx, dy = divmod(int(action), 3)
        step = SCENE["loc_step"]
        self._target = np.round(self._target + step * np.array([dx - 1, dy - 1]), 6)
        self._target = np.clip(
            self._target,
            [SCENE["loc_target_x"][0], SCENE["loc_target_y"][0]],
            [SCENE["loc_target_x"][1], SCENE["loc_target_y"][1]],
        )
        self._observe()
        success = self._centred()
        return self._finish(1.0 if success else -0.01, success, {})


class ReachingEnv(_BulletEnv):
    """Touch a cube with a Kuka arm's gripper, seen from a camera locked on the cube.

    uint8[64, 64, 3] frames, Discrete(25).
    """

    def __init__(self, obs_size: int = 64, render_mode: str | None = None, fast_render=True):
        super().__init__(obs_size, render_mode, fast_render)
        self.action_space = gym.spaces.Discrete(25)
        self._max_steps = SCENE["reach_max_steps"]

    def _connect(self):
        super()._connect()
        c = self._client
        self._kuka = pb.loadSDF("kuka_iiwa/kuka_with_gripper2.sdf", physicsClientId=c)[0]
        pb.createConstraint(
            self._kuka,
            -1,
            -1,
            -1,
            pb.JOINT_FIXED,
            [0, 0, 0],
            [0, 0, 0],
            [-0.1, 0.0, 0.07],
            physicsClientId=c,
        )
        pb.setGravity(0, 0, -9.8, physicsClientId=c)
        infos = [
            pb.getJointInfo(self._kuka, j, physicsClientId=c)
            for j in range(pb.getNumJoints(self._kuka, physicsClientId=c))
        ]
        self._joints = [i[0] for i in infos if i[2] != pb.JOINT_FIXED]
        assert len(self._joints) == 12, self._joints
        lo = np.array([i[8] for i in infos if i[2] != pb.JOINT_FIXED])
        hi = np.array([i[9] for i in infos if i[2] != pb.JOINT_FIXED])
        unlimited = lo >= hi
        self._lo = np.where(unlimited, -np.pi, lo)
        self._hi = np.where(unlimited, np.pi, hi)
        names = {i[12].decode(): i[0] for i in infos}
        self._tips = (names["left_finger_tip"], names["right_finger_tip"])
        self._links = range(-1, len(infos))
        if self.fast_render:
            # The camera is locked on the cube, so floor, table and cube are one picture per
            # episode; the arm, drawn alone, is posed from the physics client when in view.
            _load_scenery(self._static)
            self._static_cube = _load_cube(self._static)
            self._arm = pb.loadSDF(
                "kuka_iiwa/kuka_with_gripper2.sdf", physicsClientId=self._moving
            )[0]
            visuals = pb.getVisualShapeData(self._arm, physicsClientId=self._moving)
            self._rgba = {v[1]: v[7] for v in visuals}  # link -> its material colour
            self._shown: dict = {}

    def _moving_in_view(self, view) -> bool:
        """Poses the render client's arm from the physics client, each link shown only if its
        box meets the view (a link with alpha 0 costs TinyRenderer nothing); False if none."""
        c, m = self._client, self._moving
        boxes = np.array([pb.getAABB(self._kuka, link, physicsClientId=c) for link in self._links])
        shown = _in_view(boxes[:, 0] - _CULL_MARGIN, boxes[:, 1] + _CULL_MARGIN, view, self._proj)
        for link, show in zip(self._links, shown.tolist(), strict=True):
            if show != self._shown.get(link) and link in self._rgba:
                rgba = self._rgba[link] if show else (*self._rgba[link][:3], 0.0)
                pb.changeVisualShape(self._arm, link, rgbaColor=rgba, physicsClientId=m)
            self._shown[link] = show
        if not any(shown):
            return False
        pos, orn = pb.getBasePositionAndOrientation(self._kuka, physicsClientId=c)
        pb.resetBasePositionAndOrientation(self._arm, pos, orn, physicsClientId=m)
        states = pb.getJointStates(self._kuka, self._joints, physicsClientId=c)
        for j, (q, *_) in zip(self._joints, states, strict=True):
            pb.resetJointState(self._arm, j, q, physicsClientId=m)
        return True

    def _drive(self):
        """Position control of the 12 joints towards ``self._q``."""
        pb.setJointMotorControlArray(
            self._kuka,
            self._joints,
            pb.POSITION_CONTROL,
            targetPositions=self._q.tolist(),
            physicsClientId=self._client,
        )

    def _effector(self) -> np.ndarray:
        pos = [pb.getLinkState(self._kuka, t, physicsClientId=self._client)[0] for t in self._tips]
        return np.mean(pos, axis=0)

    def _observe(self):
        eye = self._cube_pos + np.array(SCENE["reach_eye_offset"])
        self._obs = self._render(eye, self._cube_pos)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if self._client is None:
            self._connect()
        c = self._client
        self._q = np.zeros(12)
        for j in self._joints:
            pb.resetJointState(self._kuka, j, 0.0, 0.0, physicsClientId=c)
        self._drive()
        xy = [
            self.np_random.uniform(*SCENE["reach_cube_x"]),
            self.np_random.uniform(*SCENE["reach_cube_y"]),
        ]
        self._cube_pos = np.array([*xy, SCENE["cube_z"]])
        pb.resetBasePositionAndOrientation(
            self._cube, self._cube_pos.tolist(), [0, 0, 0, 1], physicsClientId=c
        )
        if self.fast_render:
            self._layers.clear()
            pb.resetBasePositionAndOrientation(
                self._static_cube,
                self._cube_pos.tolist(),
                [0, 0, 0, 1],
                physicsClientId=self._static,
            )
        self._steps, self._return = 0, 0.0
        self._observe()
        return self._obs.copy(), {"native_reward": 0.0}

    def step(self, action):
        self._check_action(action)
        a = int(action)
        c = self._client
        if a > 0:
            j, sign = divmod(a - 1, 2)
            self._q[j] = np.clip(
                self._q[j] + (SCENE["reach_step"] if sign == 0 else -SCENE["reach_step"]),
                self._lo[j],
                self._hi[j],
            )
            self._drive()
        for _ in range(SCENE["reach_substeps"]):
            pb.stepSimulation(physicsClientId=c)
        # The cube is fixed in place: the task is to reach it, and a nudged cube would also move
        # the camera that is locked on it.
        pb.resetBasePositionAndOrientation(
            self._cube, self._cube_pos.tolist(), [0, 0, 0, 1], physicsClientId=c
        )
        self._observe()
        dist = float(np.linalg.norm(self._effector() - self._cube_pos))
        success = dist <= SCENE["reach_tolerance"]
        return self._finish(1.0 if success else -0.02, success, {"distance": dist})
