"""The ball as the state-oracle observation and the +filter's projection read it (``env.ball_source``),
and the estimate that aims a tracker gimbal (``env.gimbal_aim=tracker``).

Owns the choice between the simulator's ground truth and the estimate of ``estimator.py``
computed in the batched env as the robot would compute it (built where either reads it): the
head camera rendered at ``env.estimator.supersample`` × (16 × 9) with one ray per pixel (its own
MuJoCo-Warp render context, independent of the policy's camera), the ball mask, the training's depth noise
(``randomize_depth`` with the knobs of ``env.camera``, on its own random stream so the truth and
the estimator runs of one seed see the same throws), the camera's pose from the simulator, and
one ``BallEstimator`` over all worlds. In a gimbal scene the head camera is the gimbal's, so the
estimate comes from the camera the gimbal points. It reads simulator state and never writes it;
the critic, the rewards, the barriers' training terms, hits and the launcher keep the truth.

Where the estimate has no valid track the oracle reads the parked ball (where training's oracle
saw a ball out of play: by the world's home) with zero velocity, and the projection's gate is off.
"""

from __future__ import annotations

import dataclasses

import torch

from pacman_rl.config import Config
from pacman_rl.envs.perception import DepthCamera, randomize_depth
from pacman_rl.estimator import BallEstimate, BallEstimator, CameraModel

ESTIMATOR_SEED_OFFSET = 22
"""The estimator input's noise stream is seeded with ``cfg.seed`` + this (not the env's stream)."""


class BallSource:
    """``truth`` or ``estimator`` ball state for N worlds (``Config.env.ball_source``); the
    estimator runs where that or the tracker gimbal (``env.gimbal_aim=tracker``) reads it."""

    def __init__(self, cfg: Config, sim):
        self.mode = cfg.env.ball_source
        """What the oracle and the +filter read: ``truth`` or ``estimator``."""
        self.sim = sim
        self.estimator: BallEstimator | None = None
        """The estimator (``estimator`` mode, or a tracker gimbal)."""
        tracker = cfg.env.perception == "gimbal" and cfg.env.gimbal_aim == "tracker"
        if self.mode != "estimator" and not tracker:
            return
        ec = cfg.env.estimator
        self.cfg = ec
        self.noise = cfg.env.camera
        """The training's depth-noise knobs (applied where ``env.estimator.input_noise``)."""
        cam_cfg = dataclasses.replace(cfg.env.camera, supersample=ec.supersample, far=ec.far)
        self.camera = DepthCamera(sim, cam_cfg, graph_key="render_estimator")
        self.camera_model = CameraModel(self.camera.width, self.camera.height, cfg.sim.camera_fovy)
        self.estimator = BallEstimator(sim.num_worlds, self.camera_model, sim.control_dt, ec, sim.torch_device)
        self.gen = torch.Generator(device=sim.torch_device).manual_seed(cfg.seed + ESTIMATOR_SEED_OFFSET)
        n = sim.num_worlds
        self.depth = torch.full((n, self.camera.height, self.camera.width), ec.far, device=sim.torch_device)
        """(N, 9k, 16k) the estimator's last input (noisy masked planar depth), m."""
        self.visible = torch.zeros(n, dtype=torch.bool, device=sim.torch_device)
        """(N,) ball pixels in the last clean render (the ball is in view)."""

    @property
    def estimate(self) -> BallEstimate | None:
        return None if self.estimator is None else self.estimator.estimate

    def update(self, reset: torch.Tensor, advance: bool = True) -> None:
        """After the step's state is final (and after auto-reset): render the head camera, corrupt,
        estimate. Worlds in ``reset`` start with no track. ``advance=False``: a second pass in the
        same control step (after an auto-reset) that only forgets the ``reset`` worlds' tracks."""
        if self.estimator is None:
            return
        self.estimator.reset(reset)
        if not advance:
            return
        sim, cam = self.sim, self.sim.index.camera
        clean = self.camera.render_full()  # (N, 9k, 16k)
        self.visible.copy_((clean < self.cfg.far).flatten(1).any(-1))
        depth = clean
        if self.cfg.input_noise:
            depth = randomize_depth(clean, self.cfg.far, self.noise, self.gen)
        self.depth.copy_(depth)
        rot = sim.cam_xmat[:, cam].reshape(-1, 3, 3)  # (N, 3, 3) camera → world
        self.estimator.update(depth, sim.cam_xpos[:, cam], rot)

    def ball(self, st: dict, live: torch.Tensor, park_w: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(pos_w (N, 3), vel_w (N, 3), live (N,), radius (N,)): the truth (the simulator's ball, the
        launcher's ``live`` flag and radius), or the estimate where valid (else ``park_w`` (N, 3) at
        rest, not live) with the estimator's nominal radius."""
        if self.mode != "estimator":
            return st["ball_pos_w"], st["ball_vel_w"], live, self.sim.ball_radius
        est = self.estimator.estimate
        valid = est.valid.unsqueeze(-1)
        pos = torch.where(valid, est.pos_w, park_w)
        vel = torch.where(valid, est.vel_w, torch.zeros_like(est.vel_w))
        return pos, vel, est.valid, torch.full_like(self.sim.ball_radius, self.cfg.ball_radius)

