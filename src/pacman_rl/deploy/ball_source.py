"""The robot's own ball-state source: the head camera's depth + ball mask through ``estimator.py``.

Owns what the deploy loop needs to run a state-oracle policy (and the +filter) without an external
ball tracker (``--ball-source estimator``):

- ``CameraPose``: the head camera's pose in the world from the robot's state, as
  ``pose.LegOdometry`` does for the feet: the CPU MuJoCo model posed with the IMU attitude and
  the measured joint angles (forward kinematics of the chain pelvis → torso → camera), the
  pelvis's xy from the pose source and its height from the lower foot standing on the floor;
- ``EstimatorBallSource``: per control step, the camera's (H, W) depth and mask → masked planar
  depth → ``OneBallEstimator`` (the estimator's numpy path) → the ``BallState`` the policy reads
  (the ball relative to the pelvis in its heading frame; the pelvis's velocity from successive
  poses), with the estimate, its covariance and the validity flag kept for recordings. Where there
  is no valid track the policy sees the parked ball by its home (what training's oracle saw of a
  ball out of play). ``live`` is ``switch.live_track`` of the estimate: an airborne ball closing
  on the camera (a ball resting or rolling in view is tracked, but not live).

Bad input is one line (``ValueError``): a camera that gives no ball mask, or a mask whose shape is
not the depth image's. It imports CPU MuJoCo (for the kinematics) but neither warp nor mujoco_warp.
"""

from __future__ import annotations

import math

import numpy as np

from pacman_rl.config import EstimatorCfg, ThrowCfg, TrackerCfg
from pacman_rl.deploy.backend import BallState, RobotState
from pacman_rl.deploy.pose import yaw_of_quat
from pacman_rl.estimator import BallEstimate, CameraModel, OneBallEstimator
from pacman_rl.switch import live_track


class CameraPose:
    """The head camera's world pose from one ``RobotState`` and the pelvis's xy."""

    def __init__(self, model=None):
        from pacman_rl.deploy.pose import RobotKinematics
        from pacman_rl.sim.scene import default_qpos

        self.kinematics = k = RobotKinematics(model)
        self.camera = k.index.camera
        # the foot origins' height above the floor when standing (the default stand touches it)
        k.data.qpos[:] = default_qpos(k.model, k.index)
        k.mujoco.mj_kinematics(k.model, k.data)
        self.foot_height = float(k.data.xpos[k.feet, 2].min())

    def __call__(self, state: RobotState, xy, gimbal_angle: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(camera position (3,), camera → world rotation (3, 3), pelvis position (3,)), world, m."""
        k = self.kinematics
        d = k.update(state, gimbal_angle, cameras=True)
        root = d.xpos[k.index.root_body]
        pelvis = np.array([float(xy[0]), float(xy[1]), self.foot_height - float(d.xpos[k.feet, 2].min() - root[2])])
        cam_pos = pelvis + (d.cam_xpos[self.camera] - root)
        return cam_pos, d.cam_xmat[self.camera].reshape(3, 3).copy(), pelvis


class EstimatorBallSource:
    """``BallState`` from the camera through the estimator, one ``update`` per control step.

    ``camera``: a callable giving (depth (H, W) planar metres, ball mask (H, W) bool[, stamp]), the
    backend's ``camera``; ``fovy``: its vertical field of view, degrees; ``dt``: the control step.
    """

    def __init__(self, camera, fovy: float, dt: float, cfg: EstimatorCfg | None = None,
                 pose: CameraPose | None = None, where: str = "the robot", live_cfg: TrackerCfg | None = None):
        self.read = camera
        self.where = where
        self.cfg = cfg or EstimatorCfg()
        self.live_cfg = live_cfg or TrackerCfg()
        """The thresholds of ``switch.live_track`` (the tracker's): when the estimate is a live throw."""
        self.dt = dt
        depth, mask = self._image()
        self.camera_model = CameraModel(depth.shape[1], depth.shape[0], float(fovy))
        self.estimator = OneBallEstimator(self.camera_model, dt, self.cfg)
        """The one-ball path of the estimator (numpy; the same estimates as ``BallEstimator``)."""
        self.pose = pose or CameraPose()
        park = ThrowCfg().park_offset
        self._park = np.array([park[0], park[1], max(park[2], self.cfg.ball_radius)])
        self.home_xy = np.zeros(2)
        """Where the robot's station is (the parked ball lies by it), world frame."""
        self._pelvis_prev: np.ndarray | None = None
        self.pelvis_vel_w = np.zeros(3)
        """(3,) the pelvis's velocity from successive poses, m/s (low-passed)."""
        self.estimate_h: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        """(pos (3,), vel (3,), cov (6, 6)) of the latest estimate relative to the pelvis, heading frame."""
        self.warm_up()

    @property
    def estimate(self) -> BallEstimate:
        """The latest estimate (world frame of the pose source), for recordings and tests."""
        return self.estimator.estimate

    def _image(self) -> tuple[np.ndarray, np.ndarray]:
        """One camera reading, checked: (depth (H, W), mask (H, W) bool)."""
        reading = self.read()
        if not isinstance(reading, (tuple, list)) or len(reading) not in (2, 3) or reading[1] is None:
            raise ValueError(f"the camera of {self.where} gives no ball mask: --ball-source estimator needs "
                             "(depth, mask) from a ball tracker (deploy/segmenter.py)")
        depth, mask = np.asarray(reading[0], dtype=np.float64), np.asarray(reading[1])
        if depth.ndim != 2 or mask.shape != depth.shape:
            raise ValueError(f"the camera of {self.where} gives a {mask.shape} mask for a {depth.shape} depth "
                             "image: the ball mask must be the depth image's size")
        return depth, mask.astype(bool)

    def warm_up(self) -> None:
        """Run the estimator's first calls (allocation, first-call costs) at start, then forget."""
        empty = np.full((self.camera_model.height, self.camera_model.width), math.inf)
        for _ in range(3):  # the path ``update`` takes: the raw depth with the ball's mask
            self.estimator.update(empty, np.zeros(3), np.eye(3), mask=empty < 0)
        self.estimator.reset()

    def reset(self, home_xy=(0.0, 0.0)) -> None:
        """A new run: no track; the station at ``home_xy``."""
        self.estimator.reset()
        self.home_xy = np.asarray(home_xy, dtype=np.float64)[:2]
        self._pelvis_prev = None
        self.pelvis_vel_w = np.zeros(3)

    def update(self, state: RobotState, xy, image: tuple[np.ndarray, np.ndarray] | None = None,
               gimbal_angle: float | None = None) -> BallState:
        """This step's ball state for the policy: ``state`` and the pose source's ``xy`` place the
        camera; ``image`` is this step's camera reading (read here when None)."""
        depth, mask = self._image() if image is None else image[:2]
        cam_pos, cam_rot, pelvis = self.pose(state, xy, gimbal_angle)
        self.estimator.update(depth, cam_pos, cam_rot, mask=mask)  # the mask's pixels with a return
        if self._pelvis_prev is not None:  # one-pole low-pass of the pose's finite difference, 0.1 s
            raw = (pelvis - self._pelvis_prev) / self.dt
            a = self.dt / (self.dt + 0.1)
            self.pelvis_vel_w = (1 - a) * self.pelvis_vel_w + a * raw
        self._pelvis_prev = pelvis
        yaw = yaw_of_quat(state.quat)
        c, s = math.cos(yaw), math.sin(yaw)
        to_h = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world → heading frame
        x, P = self.estimator.x, self.estimator.P
        block = np.zeros((6, 6))
        block[:3, :3] = block[3:, 3:] = to_h
        pos_h, vel_h = to_h @ (x[:3] - pelvis), to_h @ (x[3:] - self.pelvis_vel_w)
        self.estimate_h = (pos_h, vel_h, block @ P @ block.T)
        live = bool(live_track(x[:3], x[3:], self.estimator.valid, cam_pos, self.live_cfg.min_closing_speed,
                               self.live_cfg.min_height, self.cfg.floor_height))
        if self.estimator.valid:  # the policy reads a valid track's ball; the switch hands over on a live one
            return BallState(pos_h.copy(), vel_h.copy(), live)
        park_w = np.array([self.home_xy[0] + self._park[0], self.home_xy[1] + self._park[1], self._park[2]])
        return BallState(to_h @ (park_w - pelvis), to_h @ -self.pelvis_vel_w, False)
