"""The paper's two PyBullet tasks (section 4.2), built from its description with pybullet_data.

Both render with the CPU TinyRenderer (no GUI, no OpenGL) at ``obs_size`` x ``obs_size``.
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

import gymnasium as gym
import numpy as np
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


class _BulletEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, obs_size: int = 64, render_mode: str | None = None):
        if isinstance(obs_size, bool) or not isinstance(obs_size, int) or obs_size < 8:
            raise ValueError(f"obs_size must be an int >= 8, got {obs_size!r}")
        self.obs_size = obs_size
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(0, 255, (obs_size, obs_size, 3), np.uint8)
        self._client = None
        self._proj = pb.computeProjectionMatrixFOV(SCENE["fov"], 1.0, 0.05, 5.0)

    def _connect(self):
        self._client = pb.connect(pb.DIRECT)
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self._client)
        pb.loadURDF("plane.urdf", physicsClientId=self._client)
        pb.loadURDF("table/table.urdf", SCENE["table_pos"], physicsClientId=self._client)
        self._cube = pb.loadURDF(
            "cube_small.urdf", [1.0, 0.0, SCENE["cube_z"]], physicsClientId=self._client
        )
        pb.changeVisualShape(
            self._cube, -1, rgbaColor=[1, 1, 1, 1], textureUniqueId=-1, physicsClientId=self._client
        )

    def _render(self, eye, target) -> np.ndarray:
        view = pb.computeViewMatrix(eye, target, [0, 0, 1])
        _, _, rgba, _, _ = pb.getCameraImage(
            self.obs_size,
            self.obs_size,
            view,
            self._proj,
            shadow=0,
            renderer=pb.ER_TINY_RENDERER,
            flags=_RENDER_FLAGS,
            physicsClientId=self._client,
        )
        return np.asarray(rgba, np.uint8).reshape(self.obs_size, self.obs_size, 4)[..., :3].copy()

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

    def close(self):
        if self._client is not None:
            pb.disconnect(self._client)
            self._client = None


class LocalizationEnv(_BulletEnv):
    """Centre a pan camera on a white cube. uint8[64, 64, 3] frames, Discrete(9)."""

    def __init__(self, obs_size: int = 64, render_mode: str | None = None):
        super().__init__(obs_size, render_mode)
        self.action_space = gym.spaces.Discrete(9)
        self._max_steps = SCENE["loc_max_steps"]

    def _observe(self):
        tz = SCENE["table_z"]
        self._obs = self._render(SCENE["loc_eye"], [*self._target, tz])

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
        pb.resetBasePositionAndOrientation(
            self._cube,
            [*self._cube_xy, SCENE["cube_z"]],
            [0, 0, 0, 1],
            physicsClientId=self._client,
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

    def __init__(self, obs_size: int = 64, render_mode: str | None = None):
        super().__init__(obs_size, render_mode)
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
