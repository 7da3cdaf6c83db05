"""The robot as CPU MuJoCo: the project's scene stepped by the ``mujoco`` C bindings, a head-camera
depth image with a ball mask from MuJoCo's ray casting (``mj_multiRay``, no OpenGL), and a thrower
that replays the benchmark's seeded throws.

Implements ``RobotBackend`` with every capability (robot state, ground-truth base pose and ball
state, the depth camera, the gimbal where the scene has one, hit and fall events). The gimbal is
aimed as in training (``gimbal_aim``): by the oracle at the true ball, or by the tracker
(``contract.GimbalTracker``, the env's rule) at the estimate of ``estimator.py`` from this robot's
own camera, so a gimbal policy runs without the simulator's truth. Each
``send_targets`` advances the simulation by one control step
(``substeps`` physics steps, each preceded by the release's motor model ``g1.motor_command`` when
``SimCfg.motor_model`` is on), so the loop's clock is the simulation's. The camera sees what the
training renderer sees: only the ball's geom group and the robot's collision group are traced.
``ray_cast_rgbd`` casts the same rays for any pinhole camera (a real camera's intrinsics at any pose)
and colours them by geom, for the synthetic scenes of the real-camera path (``deploy/realsense.py``).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import torch

from pacman_rl.config import EnvCfg, EstimatorCfg, SimCfg, ThrowCfg, TrackerCfg
from pacman_rl.contract import GimbalTracker, gimbal_target
from pacman_rl.deploy.backend import (
    BALL_STATE,
    BASE_POSE,
    DEPTH_CAMERA,
    GIMBAL,
    ROBOT_STATE,
    SIMULATED,
    BallState,
    RobotBackend,
    RobotState,
)
from pacman_rl.deploy.pose import yaw_of_quat
from pacman_rl.envs.launcher import Throws, launch_state
from pacman_rl.envs.rewards import fall_state
from pacman_rl.robot import g1
from pacman_rl.rotations import projected_gravity
from pacman_rl.sim.scene import BALL_GROUP, BALL_PARK, OCCLUDER_GROUPS, SceneIndex, build_model, default_qpos


def ray_cast_rgbd(model, data, pos_w, rot_w: np.ndarray, pinhole, groups: np.ndarray | None = None,
                  exclude_body: int = -1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pinhole camera's view by ray casting (``mj_multiRay``): (planar depth (H, W) m along the optical
    axis, 0 where no geom is hit; RGB (H, W, 3) uint8, each pixel its geom's ``rgba``, black where
    none; geom id (H, W), −1 where none).

    ``pos_w`` (3,) and ``rot_w`` (3, 3, world ← optical: x right, y down, z forward) place the camera;
    ``pinhole`` is a ``deploy.reprojection.Pinhole`` (one ray through each pixel centre); ``groups``:
    the geom groups traced (None: all)."""
    rays = pinhole.rays().reshape(-1, 3)
    unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    vec = np.ascontiguousarray((unit @ np.asarray(rot_w, dtype=np.float64).T).reshape(-1))
    n = unit.shape[0]
    geomid = np.zeros(n, dtype=np.int32)
    dist = np.zeros(n, dtype=np.float64)
    mujoco.mj_multiRay(model, data, np.asarray(pos_w, dtype=np.float64), vec, groups, 1, exclude_body, geomid, dist,
                       None, n, mujoco.mjMAXVAL)
    hit = geomid >= 0
    depth = np.where(hit, dist * unit[:, 2], 0.0).reshape(pinhole.height, pinhole.width)
    rgb = np.zeros((n, 3), dtype=np.uint8)
    rgb[hit] = np.round(255 * model.geom_rgba[geomid[hit], :3]).astype(np.uint8)
    return depth, rgb.reshape(pinhole.height, pinhole.width, 3), geomid.reshape(pinhole.height, pinhole.width)


def mount_views(model, data, body: int, mount, depth_pinhole, color_pinhole, depth_to_color,
                groups: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """What an RGB-D camera on ``mount`` (a ``deploy.reprojection.CameraMount`` on body ``body``) sees:
    (planar depth (H, W) m of its depth camera, 0 = no return; RGB (H', W', 3) uint8 of its colour
    camera, placed by ``depth_to_color`` = (R, t), colour ← depth), both by ``ray_cast_rgbd``."""
    rot_b, pos_b = data.xmat[body].reshape(3, 3), data.xpos[body]
    rot_d = rot_b @ mount.rotation()
    pos_d = pos_b + rot_b @ np.asarray(mount.pos, dtype=np.float64)
    r, t = (np.asarray(a, dtype=np.float64) for a in depth_to_color)
    rot_c = rot_d @ r.T  # world ← colour
    pos_c = pos_d - rot_c @ t
    depth = ray_cast_rgbd(model, data, pos_d, rot_d, depth_pinhole, groups)[0]
    rgb = ray_cast_rgbd(model, data, pos_c, rot_c, color_pinhole, groups)[1]
    return depth, rgb


class MujocoBackend(RobotBackend):
    """A G1 in CPU MuJoCo with a ray-cast depth camera, a gimbal (``gimbal=True``) aimed by the
    oracle or the tracker (``gimbal_aim``; ``estimator_cfg``, ``tracker_cfg``: the tracker's
    estimator and aim) and a seeded ball thrower. The camera sees the ball past the robot's
    collision capsules or its visual meshes (``occluders``, as ``env.camera.occluders``). A thrown
    ball is live for ``ThrowCfg.max_flight`` s, as in training: any contact with the robot
    meanwhile is a hit, also after a bounce; then it is parked."""

    name = "the MuJoCo robot"

    def __init__(self, sim_cfg: SimCfg | None = None, image_size: tuple[int, int] = (64, 36), gimbal: bool = False,
                 gimbal_aim: str = "oracle", estimator_cfg: EstimatorCfg | None = None,
                 tracker_cfg: TrackerCfg | None = None, occluders: str = "collision"):
        if occluders not in OCCLUDER_GROUPS:
            raise ValueError(f"occluders {occluders!r}: expected {' or '.join(OCCLUDER_GROUPS)}")
        if gimbal_aim not in ("oracle", "tracker"):
            raise ValueError(f"gimbal aim {gimbal_aim!r}: expected oracle or tracker")
        if gimbal_aim == "tracker" and not gimbal:
            raise ValueError("gimbal aim tracker points a gimbal: build the MuJoCo robot with gimbal=True")
        self.cfg = sim_cfg or SimCfg()
        self.capabilities = frozenset({ROBOT_STATE, BASE_POSE, BALL_STATE, DEPTH_CAMERA, SIMULATED}
                                      | ({GIMBAL} if gimbal else set()))
        self.gimbal = gimbal
        self.env_cfg = EnvCfg()
        self.live_time = ThrowCfg().max_flight
        self.model = build_model(self.cfg, gimbal=gimbal)
        self.data = mujoco.MjData(self.model)
        self._frame = None
        """The last rendered camera frame with its key (time, pose)."""
        self._camera_used = False
        self.index = SceneIndex.from_model(self.model)
        self.width, self.height = image_size
        self.substeps = self.cfg.substeps
        self.control_dt = self.cfg.timestep * self.cfg.substeps
        self._rays = self._camera_rays()
        self._groups = np.zeros(6, dtype=np.uint8)
        self._groups[[BALL_GROUP, OCCLUDER_GROUPS[occluders]]] = 1
        self.ball_in_flight = False
        self._torso = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
        self.gimbal_aim = gimbal_aim
        """What points the gimbal: ``oracle`` (the true ball) or ``tracker`` (this robot's estimate)."""
        self.tracker: GimbalTracker | None = None
        """The tracker's aim (``gimbal_aim="tracker"``), fed by ``tracker_estimator``."""
        if gimbal and gimbal_aim == "tracker":
            from pacman_rl.estimator import BallEstimator, CameraModel

            fovy = float(self.model.cam_fovy[self.index.camera])
            self.tracker_estimator = BallEstimator(1, CameraModel(self.width, self.height, fovy), self.control_dt,
                                                   estimator_cfg, dtype=torch.float64)
            """The estimate the tracker aims at: this camera's depth and ball mask, its pose the simulator's."""
            self.tracker = GimbalTracker(1, self.control_dt, self.cfg, tracker_cfg, dtype=torch.float64,
                                         floor_height=self.tracker_estimator.cfg.floor_height)
        self.reset()

    # ------------------------------------------------------------------ robot

    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = default_qpos(self.model, self.index)
        self.data.ctrl[: g1.NUM_JOINTS] = g1.DEFAULT_JOINT_POS
        mujoco.mj_forward(self.model, self.data)
        self.ball_in_flight = False
        self._thrown_at = 0.0
        self._events = {"hit": False, "fell": False}
        self._collapse = torch.zeros(1, dtype=torch.float64)
        if self.tracker is not None:
            self.tracker.reset()
            self.tracker_estimator.reset()

    def read_state(self) -> RobotState:
        d, ix = self.data, self.index
        return RobotState(q=d.qpos[ix.joint_qpos].copy(), dq=d.qvel[ix.joint_qvel].copy(),
                          quat=d.qpos[3:7].copy(), gyro=d.qvel[3:6].copy(), stamp=float(d.time))

    def send_targets(self, q_target: np.ndarray) -> None:
        q_target = np.asarray(q_target, dtype=np.float64)
        if q_target.shape != (g1.NUM_JOINTS,) or not np.isfinite(q_target).all():
            raise ValueError(f"q_target: expected 29 finite values, got shape {q_target.shape}")
        self.data.ctrl[: g1.NUM_JOINTS] = q_target
        if self.gimbal:
            self._aim_gimbal()
        hit = False
        for _ in range(self.substeps):
            if self.cfg.motor_model:
                self._apply_motor_model(q_target)
            mujoco.mj_step(self.model, self.data)
            hit |= self.ball_in_flight and self.ball_hits_robot()
        fell, self._collapse = fall_state(torch.tensor([self.data.qpos[2]]),
                                          projected_gravity(torch.tensor(self.data.qpos[3:7]).unsqueeze(0)),
                                          self._collapse, self.control_dt, self.env_cfg)
        self._events = {"hit": bool(hit), "fell": bool(fell[0])}
        self._update_ball()
        if self._camera_used:  # the next frame, captured while the robot moved (not on the loop's time)
            self._frame = ((float(self.data.time), self.data.qpos.tobytes()), self._render())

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
        yaw = torch.tensor([yaw_of_quat(d.qpos[3:7])], dtype=torch.float64)
        pos, vel, _ = launch_state(one, torch.tensor(d.qpos[:2]).unsqueeze(0), yaw, None, self.cfg.timestep)
        b, v = ix.ball_qpos.start, ix.ball_qvel.start
        d.qpos[b : b + 3] = pos[0].numpy()
        d.qpos[b + 3 : b + 7] = [1, 0, 0, 0]
        d.qvel[v : v + 6] = [*vel[0].numpy(), 0, 0, 0]
        self.model.geom_size[ix.ball_geom, 0] = float(one.radius[0])
        mujoco.mj_forward(self.model, d)
        self.ball_in_flight = True
        self._thrown_at = float(d.time)

    def _update_ball(self) -> None:
        """Park the ball once its live time is over."""
        if self.ball_in_flight and self.data.time - self._thrown_at > self.live_time:
            self.park_ball()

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
        """(H, W) planar depth in metres (inf where no hit) and (H, W) bool ball mask of the current
        state. Once read, the camera renders its next frame in ``send_targets``, after the physics,
        as a real camera captures while the robot moves: reading it then costs the loop nothing. A
        frame is the current state's only (its time and pose are its key); any other state renders."""
        self._camera_used = True
        key = (float(self.data.time), self.data.qpos.tobytes())
        if self._frame is not None and self._frame[0] == key:
            return self._frame[1]
        image = self._render()
        self._frame = (key, image)
        return image

    def _render(self) -> tuple[np.ndarray, np.ndarray]:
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

    # ------------------------------------------------------------------ the other capabilities

    def ball_state(self) -> BallState:
        """Ground truth: ball position and velocity relative to the pelvis in the heading frame."""
        d, ix = self.data, self.index
        yaw = yaw_of_quat(d.qpos[3:7])
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        b, v = ix.ball_qpos.start, ix.ball_qvel.start
        return BallState(rot @ (d.qpos[b : b + 3] - d.qpos[:3]), rot @ (d.qvel[v : v + 3] - d.qvel[:3]),
                         self.ball_in_flight)

    def base_pose(self) -> tuple[np.ndarray, float]:
        """Ground truth: pelvis xy and heading."""
        return self.data.qpos[:2].copy(), yaw_of_quat(self.data.qpos[3:7])

    def gimbal_angle(self) -> float:
        if not self.gimbal:
            raise NotImplementedError(f"{self.name} was built without a gimbal")
        return float(self.data.qpos[self.index.gimbal_qpos])

    def _aim_gimbal(self) -> None:
        """The aim of training into the gimbal's servo target, at the start of a control step: the
        oracle's (``contract.gimbal_target`` of the true ball), or the tracker's at the estimate
        after this step's frame."""
        if self.tracker is not None:
            self.aim_gimbal(self.track())
            return
        d, ix = self.data, self.index
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64).unsqueeze(0)  # noqa: E731
        pitch = gimbal_target(t(d.xpos[self._torso]), t(d.xquat[self._torso]), t(d.qpos[ix.ball_qpos][:3]),
                              torch.tensor([self.ball_in_flight]), self.cfg)
        d.ctrl[self.model.nu - 1] = float(pitch[0])

    def track(self):
        """The tracker's estimate (``estimator.BallEstimate``, N = 1) after this instant's frame of the
        camera: its depth where the mask says ball, its pose the simulator's (as the env's)."""
        depth, mask = self.camera()
        d, cam = self.data, self.index.camera
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64)).unsqueeze(0)  # noqa: E731
        masked = np.where(mask, depth, np.inf)
        return self.tracker_estimator.update(t(masked), t(d.cam_xpos[cam]), t(d.cam_xmat[cam].reshape(3, 3)))

    def aim_gimbal(self, estimate) -> float:
        """The tracker's pitch command for ``estimate`` (an ``estimator.BallEstimate`` of one ball,
        world frame) from the torso's current pose, into the gimbal's servo target; returns it, rad."""
        d = self.data
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64)).unsqueeze(0)  # noqa: E731
        pitch = self.tracker.command(t(d.xpos[self._torso]), t(d.xquat[self._torso]),
                                     estimate.pos_w.to(torch.float64), estimate.vel_w.to(torch.float64),
                                     estimate.valid)
        d.ctrl[self.model.nu - 1] = float(pitch[0])
        return float(pitch[0])

    def events(self) -> dict[str, bool]:
        return dict(self._events)
