"""The +filter on the robot: the Joint-CBF projection (SPEC §6) of the deploy loop's joint target.

Owns the robot-side evaluation of the training code's barrier (``envs.barriers``: the same link
table, link points, gate, constraint and projection) from what the robot knows: the CPU MuJoCo
model posed with the IMU attitude, the measured joint angles and velocities and the gyro, and a
``BallState`` (the backend's, or the estimator's from the head camera: ``deploy/ball_source.py``).
Everything is expressed in the pelvis's heading frame, moving with the pelvis: the ball's
position and velocity relative to it, as the ``BallState`` gives them (the benchmark's filter uses
the ball's world velocity; the two agree while the pelvis stands still). The ball's radius is the
estimator's nominal one (the robot does not measure it). It imports CPU MuJoCo but neither warp
nor mujoco_warp, and knows nothing of policies.
"""

from __future__ import annotations

import numpy as np
import torch

from pacman_rl.config import BarrierCfg, EstimatorCfg
from pacman_rl.deploy.backend import BallState, RobotState
from pacman_rl.deploy.pose import yaw_of_quat
from pacman_rl.rotations import quat_mul, yaw_quat


class JointFilter:
    """``(state, q_target, ball) → q + v*·Δt``: the +filter's target for one control step."""

    def __init__(self, dt: float, cfg: BarrierCfg | None = None, ball_radius: float | None = None, model=None):
        import mujoco

        from pacman_rl.envs import barriers as B
        from pacman_rl.sim.scene import SceneIndex, build_model

        self.mujoco, self.B = mujoco, B
        self.cfg = cfg or BarrierCfg()
        self.dt = dt
        self.radius = torch.tensor([EstimatorCfg().ball_radius if ball_radius is None else ball_radius],
                                   dtype=torch.float64)
        self.model = model if model is not None else build_model()
        self.data = mujoco.MjData(self.model)
        self.index = SceneIndex.from_model(self.model)
        self.table = B.LinkTable.from_model(self.model, self.index, margin=self.cfg.margin,
                                            spacing=self.cfg.point_spacing, dtype=torch.float64)
        self.last = None
        """The last step's ``barriers.JointCBF`` (for recordings and tests)."""

    def __call__(self, state: RobotState, q_target: np.ndarray, ball: BallState | None) -> np.ndarray:
        """The projected target (29,), rad; ``q_target`` itself where no live ball threatens."""
        if ball is None:
            return q_target
        mj, B, d, ix, c = self.mujoco, self.B, self.data, self.index, self.cfg
        quat = torch.as_tensor(np.asarray(state.quat, dtype=np.float64))
        quat_h = quat_mul(yaw_quat(torch.tensor(-yaw_of_quat(state.quat), dtype=torch.float64)), quat)
        d.qpos[ix.root_qpos] = [0.0, 0.0, 0.0, *quat_h.numpy()]
        d.qpos[ix.joint_qpos] = state.q
        d.qvel[:] = 0.0
        d.qvel[3:6] = state.gyro  # free joint: angular velocity in the body frame, the gyro's
        d.qvel[ix.joint_qvel] = state.dq
        mj.mj_kinematics(self.model, d)
        mj.mj_comPos(self.model, d)
        mj.mj_comVel(self.model, d)
        frames = B.frames_from_mjdata(d, ix.root_body)
        pos, vel = B.link_points(self.table, frames)
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64)).unsqueeze(0)  # noqa: E731
        ball_pos, ball_vel = t(ball.pos_h), t(ball.vel_h)
        gate = B.threat_gate(torch.tensor([bool(ball.live)]), ball_vel, c.min_ball_speed, ball_pos, c.sensing_range)
        out = B.joint_cbf(self.table, frames, pos, vel, ball_pos, ball_vel, self.radius, gate, t(state.q), t(q_target),
                          self.dt, alpha=c.joint_alpha, d_buf=c.buffer, delta_max=c.urgency_max,
                          t_alert=c.urgency_time, d_safe=c.safe_distance)
        self.last = out
        return out.target[0].numpy().copy()
