"""The robot as CPU MuJoCo: the project's scene stepped by the ``mujoco`` C bindings, a head-camera
depth image with a ball mask from MuJoCo's ray casting (``mj_multiRay``, no OpenGL), and a thrower
that replays the benchmark's seeded throws.

Implements ``RobotBackend``: each ``send_targets`` advances the simulation by one control step
(``substeps`` physics steps, each preceded by the release's motor model ``g1.motor_command`` when
``SimCfg.motor_model`` is on), so the loop's clock is the simulation's. The camera sees what the
training renderer sees: only the ball's geom group and the robot's collision group are traced.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import torch

from pacman_rl.config import SimCfg
from pacman_rl.deploy.backend import RobotBackend, RobotState
from pacman_rl.envs.launcher import Throws, launch_state
from pacman_rl.robot import g1
from pacman_rl.sim.scene import (BALL_GROUP, BALL_PARK, ROBOT_COLLISION_GROUP, SceneIndex, build_model,
                                 default_qpos)


class MujocoBackend(RobotBackend):
    """A G1 in CPU MuJoCo with a ray-cast depth camera and a seeded ball thrower."""

    def __init__(self, sim_cfg: SimCfg | None = None, image_size: tuple[int, int] = (64, 36), gimbal: bool = False):
        self.cfg = sim_cfg or SimCfg()
        self.model = build_model(self.cfg, gimbal=gimbal)
        self.data = mujoco.MjData(self.model)
        self.index = SceneIndex.from_model(self.model)
        self.width, self.height = image_size
        self.substeps = self.cfg.substeps
        self.control_dt = self.cfg.timestep * self.cfg.substeps
        self._rays = self._camera_rays()
        self._groups = np.zeros(6, dtype=np.uint8)
        self._groups[[BALL_GROUP, ROBOT_COLLISION_GROUP]] = 1
        self.ball_in_flight = False
        self.reset()

    # ------------------------------------------------------------------ robot

    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = default_qpos(self.model, self.index)
        self.data.ctrl[: g1.NUM_JOINTS] = g1.DEFAULT_JOINT_POS
        mujoco.mj_forward(self.model, self.data)
        self.ball_in_flight = False

    def read_state(self) -> RobotState:
        d, ix = self.data, self.index
        return RobotState(q=d.qpos[ix.joint_qpos].copy(), dq=d.qvel[ix.joint_qvel].copy(),
                          quat=d.qpos[3:7].copy(), gyro=d.qvel[3:6].copy(), stamp=float(d.time))

    def send_targets(self, q_target: np.ndarray) -> None:
        q_target = np.asarray(q_target, dtype=np.float64)
        if q_target.shape != (g1.NUM_JOINTS,) or not np.isfinite(q_target).all():
            raise ValueError(f"q_target: expected 29 finite values, got shape {q_target.shape}")
        self.data.ctrl[: g1.NUM_JOINTS] = q_target
        for _ in range(self.substeps):
            if self.cfg.motor_model:
                self._apply_motor_model(q_target)
            mujoco.mj_step(self.model, self.data)
        self._update_ball()

    def _apply_motor_model(self, q_target: np.ndarray) -> None:
        """Write ``g1.motor_command`` for the current state: the joints' servo ctrl (29,) and their
        damping (29,) in this backend's own model (its damper force is the joint friction)."""
        d, ix = self.data, self.index
        ctrl, damping = g1.motor_command(q_target, d.qpos[ix.joint_qpos], d.qvel[ix.joint_qvel])
        d.ctrl[: g1.NUM_JOINTS] = ctrl
        self.model.dof_damping[ix.joint_qvel] = damping

    def close(self) -> None:
        pass

    # ------------------------------------------------------------------ ball

    def throw(self, throws: Throws, k: int = 0) -> None:
        """Launch throw ``k`` of ``throws`` at the robot's current pose (no velocity lead)."""
        d, ix = self.data, self.index
        one = throws.index(slice(k, k + 1))
        quat = torch.tensor(d.qpos[3:7]).unsqueeze(0)
        w, x, y, z = quat[0]
        yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)).reshape(1)
        pos, vel, _ = launch_state(one, torch.tensor(d.qpos[:2]).unsqueeze(0), yaw, None, self.cfg.timestep)
        b, v = ix.ball_qpos.start, ix.ball_qvel.start
        d.qpos[b : b + 3] = pos[0].numpy()
        d.qpos[b + 3 : b + 7] = [1, 0, 0, 0]
        d.qvel[v : v + 6] = [*vel[0].numpy(), 0, 0, 0]
        self.model.geom_size[ix.ball_geom, 0] = float(one.radius[0])
        mujoco.mj_forward(self.model, d)
        self.ball_in_flight = True

    def _update_ball(self) -> None:
        if not self.ball_in_flight:
            return
        d, ix = self.data, self.index
        for c in range(d.ncon):
            con = d.contact[c]
            if ix.ball_geom in (con.geom1, con.geom2) and ix.floor_geom in (con.geom1, con.geom2):
                self.park_ball()
                return

    def park_ball(self) -> None:
        d, ix = self.data, self.index
        b, v = ix.ball_qpos.start, ix.ball_qvel.start
        d.qpos[b : b + 7] = [*BALL_PARK, 1, 0, 0, 0]
        d.qvel[v : v + 6] = 0
        self.ball_in_flight = False

    def ball_hits_robot(self) -> bool:
        """The ball touches a robot collision geom at the last physics step."""
        d, ix = self.data, self.index
        robot = set(ix.robot_geoms.tolist())
        for c in range(d.ncon):
            con = d.contact[c]
            pair = (con.geom1, con.geom2)
            if ix.ball_geom in pair and (pair[0] in robot or pair[1] in robot) and con.dist <= 0:
                return True
        return False

    # ------------------------------------------------------------------ camera

    def _camera_rays(self) -> np.ndarray:
        """(H·W, 3) unit rays through pixel centres in the camera frame (looking along −z)."""
        t = math.tan(math.radians(self.model.cam_fovy[self.index.camera]) / 2)
        cols = (2 * (np.arange(self.width) + 0.5) / self.width - 1) * t * self.width / self.height
        rows = (1 - 2 * (np.arange(self.height) + 0.5) / self.height) * t
        x, y = np.meshgrid(cols, rows)
        rays = np.stack([x, y, -np.ones_like(x)], -1).reshape(-1, 3)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) planar depth in metres (inf where no hit) and (H, W) bool ball mask."""
        d, cam = self.data, self.index.camera
        rot = d.cam_xmat[cam].reshape(3, 3)
        vec = (self._rays @ rot.T).reshape(-1)
        n = self._rays.shape[0]
        geomid = np.zeros(n, dtype=np.int32)
        dist = np.zeros(n, dtype=np.float64)
        mujoco.mj_multiRay(self.model, d, d.cam_xpos[cam].copy(), vec, self._groups, 1, -1, geomid, dist, None, n,
                           mujoco.mjMAXVAL)
        planar = dist * -self._rays[:, 2]
        depth = np.where(geomid >= 0, planar, np.inf).reshape(self.height, self.width)
        mask = (geomid == self.index.ball_geom).reshape(self.height, self.width)
        return depth, mask

    def ball_state_heading(self) -> tuple[np.ndarray, np.ndarray]:
        """Oracle: ball position and velocity relative to the pelvis in the heading frame."""
        d, ix = self.data, self.index
        w, x, y, z = d.qpos[3:7]
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        b, v = ix.ball_qpos.start, ix.ball_qvel.start
        return rot @ (d.qpos[b : b + 3] - d.qpos[:3]), rot @ (d.qvel[v : v + 3] - d.qvel[:3])
