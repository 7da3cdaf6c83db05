"""Pose sources for the walk home: where the pelvis is on the floor and which way it faces.

Owns the ``PoseSource`` interface and its implementations: ``ExternalPose`` (any callable giving
(xy, yaw): a simulator's ground truth through ``RobotBackend.base_pose``, motion capture, a
camera's visual odometry) and ``LegOdometry`` (the G1's default: heading from the IMU orientation,
position from stance-foot kinematics through the CPU MuJoCo model — the stance foot is taken to
stay where it was put down, and the pelvis is placed relative to it by forward kinematics of the
measured joint angles). It imports CPU MuJoCo (for the kinematics) but neither warp nor
mujoco_warp.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

from pacman_rl.deploy.backend import RobotState
from pacman_rl.rotations import yaw_of


def yaw_of_quat(quat: np.ndarray) -> float:
    """Heading of one (4,) w x y z quaternion, rad: the training env's ``rotations.yaw_of``."""
    return float(yaw_of(np.asarray(quat, dtype=np.float64)))


class PoseSource(ABC):
    """The base pose of the robot, one update per control step."""

    def reset(self, state: RobotState, xy=(0.0, 0.0)) -> None:  # noqa: B027 -- optional hook: no-op for stateless sources
        """Start here (``xy``, with the heading of ``state``)."""

    @abstractmethod
    def update(self, state: RobotState) -> tuple[np.ndarray, float]:
        """(xy (2,), yaw) of the pelvis for this step's ``state``, m and rad, world frame."""


class ExternalPose(PoseSource):
    """The pose from outside: a simulator's ground truth, motion capture, visual odometry."""

    def __init__(self, source: Callable[[], tuple[np.ndarray, float]]):
        self.source = source

    def update(self, state: RobotState) -> tuple[np.ndarray, float]:
        xy, yaw = self.source()
        return np.asarray(xy, dtype=np.float64)[:2], float(yaw)


class RobotKinematics:
    """CPU MuJoCo forward kinematics of the measured robot: the pelvis at the origin with the
    IMU's attitude, the measured joint angles (and the gimbal's, where it has one). Leg odometry
    and the estimator's camera pose both read bodies and the camera off it."""

    def __init__(self, model=None):
        import mujoco

        from pacman_rl.robot import g1
        from pacman_rl.sim.scene import SceneIndex, build_model

        self.mujoco = mujoco
        self.model = model if model is not None else build_model()
        self.data = mujoco.MjData(self.model)
        self.index = SceneIndex.from_model(self.model)
        self.feet = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, b) for b in g1.FOOT_BODIES]

    def update(self, state: RobotState, gimbal_angle: float | None = None, cameras: bool = False):
        """The ``MjData`` of ``state`` (body poses; camera poses with ``cameras``)."""
        d, ix = self.data, self.index
        d.qpos[ix.root_qpos] = [0.0, 0.0, 0.0, *state.quat]
        d.qpos[ix.joint_qpos] = state.q
        if ix.gimbal_qpos is not None and gimbal_angle is not None:
            d.qpos[ix.gimbal_qpos] = gimbal_angle
        self.mujoco.mj_kinematics(self.model, d)
        if cameras:
            self.mujoco.mj_camlight(self.model, d)
        return d


class LegOdometry(PoseSource):
    """IMU heading + stance-foot kinematics.

    Each step the robot model is posed with the IMU orientation and the measured joint angles at
    the origin; the feet's positions relative to the pelvis follow (world-aligned). The stance foot
    is the lower one; another foot takes over only once it is ``switch_margin`` lower (hysteresis
    through double support), and is then anchored where it is. The pelvis is the stance foot's
    anchor minus its offset. Drift comes from foot slip and from the joint encoders, not from
    integration: a still robot stays put.
    """

    def __init__(self, model=None, switch_margin: float = 0.01):
        self.kinematics = RobotKinematics(model)
        self.root = self.kinematics.index.root_body
        self.switch_margin = switch_margin
        self.stance = 0
        self.anchor = np.zeros(3)
        self.pelvis = np.zeros(3)
        self._started = False

    def _foot_offsets(self, state: RobotState) -> np.ndarray:
        """(2, 3) left and right foot origin relative to the pelvis, world-aligned, m."""
        d = self.kinematics.update(state)
        return d.xpos[self.kinematics.feet] - d.xpos[self.root]

    def reset(self, state: RobotState, xy=(0.0, 0.0)) -> None:
        rel = self._foot_offsets(state)
        self.stance = int(np.argmin(rel[:, 2]))
        self.pelvis = np.array([xy[0], xy[1], -rel[self.stance, 2]])
        self.anchor = self.pelvis + rel[self.stance]
        self._started = True

    def update(self, state: RobotState) -> tuple[np.ndarray, float]:
        if not self._started:
            self.reset(state)
        rel = self._foot_offsets(state)
        self.pelvis = self.anchor - rel[self.stance]
        other = 1 - self.stance
        if rel[other, 2] < rel[self.stance, 2] - self.switch_margin:  # the other foot is down now
            self.anchor = self.pelvis + rel[other]
            self.stance = other
        return self.pelvis[:2].copy(), yaw_of_quat(state.quat)
