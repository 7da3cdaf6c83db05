"""The walk ↔ dodge switch and the go-to controller, one definition for every user.

Owns the body-frame twist command toward a station (``goto_command``: the training env's
walk-home worlds, the deployment regime and the deploy loop), the station test (one set of
tolerances), what makes an estimated ball live (``live_track``), the "ball passed" test, the
hand-over rule (``HANDOVERS``) and the 0.5 s joint-target blend between the two policies
(``ModeSwitch``, batched over N robots: the benchmark's worlds, or the one robot of the deploy
loop). Pure torch; it must not import the simulator, so the robot's
computer runs it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

BLEND_S = 0.5
"""Walk ↔ dodge joint-target blend, s."""
HOME_POS = 0.15
"""At the station: within this distance of it, m."""
HOME_YAW = 0.15
"""At the station: within this heading error, rad."""
STILL_SPEED = 0.2
"""At the station: base slower than this, m/s."""
PASSED_S = 0.5
"""A throw has passed once no ball has been live (or seen) for this long, s: walk home then."""
GOTO_GAIN, GOTO_HEADING_GAIN, GOTO_LIMITS = 1.0, 1.5, (0.5, 0.3, 0.8)
"""The go-to controller of the walk policy between throws: gains (1/s) and per-axis limits
(m/s, m/s, rad/s) inside the walk policy's command range."""
DODGE, WALK = 0, 1
HANDOVERS = ("throw", "station")
"""When the dodge policy takes over from the walk policy:

- ``throw`` (the paper's deployment protocol, SPEC §10): the walk policy keeps the robot between
  throws — it walks back to the station, then holds a zero command there — and the dodge policy
  takes over at the step a throw is detected, with no blend, its observation history still
  holding the walk policy's actions and stance;
- ``station``: the dodge policy takes over (blended over ``BLEND_S``) as soon as the robot is back
  at its station, and stands there until the next throw (kinder to the dodge policy).

Either way the walk policy takes over once the throw has passed (``PASSED_S``), blended."""


def live_track(ball_pos_w: torch.Tensor, ball_vel_w: torch.Tensor, valid: torch.Tensor, viewer_pos_w: torch.Tensor,
               min_closing_speed: float, min_height: float, floor_height: float = 0.0) -> torch.Tensor:
    """(N,) bool: the robot's own estimate (``estimator.BallEstimate``: position, velocity (N, 3),
    validity (N,), world frame) holds a thrown ball in play: a valid track whose ball closes on
    ``viewer_pos_w`` (N, 3) (the camera) faster than ``min_closing_speed`` and flies ``min_height``
    above ``floor_height``. A ball at rest or rolling on the floor, one moving away, one that has
    passed or bounced off the robot is not live. The one rule: the gimbal tracker follows these
    tracks (``contract.GimbalTracker``, with ``env.tracker``'s thresholds), and the walk ↔ dodge
    switch hands over on them where the ball comes from the estimator (the deploy loop, the
    deployment regime on ``--ball-source estimator``). Torch tensors or numpy arrays alike."""
    rel = ball_pos_w - viewer_pos_w  # torch tensors (the env, the tracker) or numpy arrays (one robot)
    closing = -(rel * ball_vel_w).sum(-1) / ((rel * rel).sum(-1) ** 0.5 + 1e-6)
    return valid & (closing > min_closing_speed) & (ball_pos_w[..., 2] > floor_height + min_height)


def _xp(x):
    """The array module of ``x``: numpy for numpy arrays (one robot: no torch per-op cost), else torch."""
    return np if isinstance(x, np.ndarray) else torch


def _norm(v):
    """(N,) Euclidean norm over the last axis, torch or numpy."""
    return ((v * v).sum(-1)) ** 0.5


def goto_command(pos_xy, yaw, home_xy, home_yaw, gain: float = GOTO_GAIN, heading_gain: float = GOTO_HEADING_GAIN,
                 limits=GOTO_LIMITS, max_speed: float = math.inf):
    """(N, 3) body-frame twist (vx, vy, ωz) toward the station: proportional on the position error
    (heading frame) and on the heading error, clipped per axis to ``limits`` (a tuple, or a (3,)
    tensor on the device so a step makes no host copy) and the linear part's norm to ``max_speed``.
    Torch tensors or numpy arrays alike."""
    xp = _xp(pos_xy)
    err = home_xy - pos_xy
    c, s = xp.cos(yaw), xp.sin(yaw)
    ex, ey = c * err[:, 0] + s * err[:, 1], -s * err[:, 0] + c * err[:, 1]
    dyaw = xp.arctan2(xp.sin(home_yaw - yaw), xp.cos(home_yaw - yaw))
    cmd = xp.stack([gain * ex, gain * ey, heading_gain * dyaw], -1)
    if xp is np:
        lim = np.asarray(limits, dtype=cmd.dtype)
    else:
        lim = limits if torch.is_tensor(limits) else torch.tensor(limits, device=cmd.device, dtype=cmd.dtype)
    cmd = xp.maximum(xp.minimum(cmd, lim), -lim)
    if math.isfinite(max_speed):
        speed = _norm(cmd[:, :2])[:, None]
        cmd = xp.concatenate([cmd[:, :2] * (max_speed / speed.clip(min=max_speed)), cmd[:, 2:]], -1)
    return cmd


def at_home(pos_xy, yaw, speed, home_xy, home_yaw):
    """(N,) bool: at the station, facing its heading, and (nearly) still (torch or numpy)."""
    xp = _xp(pos_xy)
    dyaw = abs(xp.arctan2(xp.sin(yaw - home_yaw), xp.cos(yaw - home_yaw)))
    return (_norm(pos_xy - home_xy) < HOME_POS) & (dyaw < HOME_YAW) & (speed < STILL_SPEED)


class ModeSwitch:
    """Which policy drives each of N robots, and the blend of their joint targets.

    ``update`` once per control step, before acting, with the base pose and whether a ball is live
    (or seen): dodge → walk once a throw has passed (a ball was live and has not been for
    ``PASSED_S``) and, under ``station``, the robot is away from its station. Walk → dodge: under
    ``throw`` at the first step a ball is live, at full weight at once; under ``station`` once the
    robot is at the station (``at_home``, the speed taken from the pose's change since the last
    update, so any pose source will do). Under ``throw`` the walk policy's command is zero once it
    has reached the station (``arrived``, kept until it drifts ``2 ×`` the tolerances away).
    ``force`` sets modes from outside (a protocol's time-out), ``restart`` and ``teleported`` start
    robots over and forget their last pose (a respawn). ``mix`` moves each robot's dodge weight
    toward its mode by ``dt / BLEND_S`` per step and combines two action batches with it.
    """

    def __init__(self, n: int, dt: float, device="cpu", handover: str = "station"):
        """``device``: a torch device, or ``"numpy"``: the state in numpy arrays, for one robot
        (the deploy loop: torch's per-operation cost on tensors of one element is most of a step)."""
        if handover not in HANDOVERS:
            raise ValueError(f"handover {handover!r}: expected one of {', '.join(HANDOVERS)}")
        self.dt = dt
        self.handover = handover
        self.start = WALK if handover == "throw" else DODGE
        """The mode a robot starts in (and restarts in after a respawn): the policy that holds the station."""
        if device == "numpy":
            full = lambda value, dtype: np.full(n, value, dtype=dtype)  # noqa: E731
            long, real, boolean = np.int64, np.float32, np.bool_
        else:
            full = lambda value, dtype: torch.full((n,), value, dtype=dtype, device=device)  # noqa: E731
            long, real, boolean = torch.long, torch.float32, torch.bool
        self.mode = full(self.start, long)
        self.weight = full(float(self.start == DODGE), real)
        """(N,) weight of the dodge policy's action (1: dodge alone, 0: walk alone)."""
        self.since_ball = full(0.0, real)
        self.seen_ball = full(False, boolean)
        self.arrived = full(False, boolean)
        """(N,) ``throw``: the walk policy has reached the station since it took over (zero command)."""
        self.last_xy = None
        self._xp = np if device == "numpy" else torch

    def restart(self, mask: torch.Tensor) -> None:
        """The robots of ``mask`` (N,) start over at their station (a respawn): in the starting mode
        at full weight, no ball seen."""
        xp = self._xp
        self.mode = xp.where(mask, self.start, self.mode)
        self.weight = xp.where(mask, float(self.start == DODGE), self.weight)
        self.since_ball = xp.where(mask, 0.0, self.since_ball)
        self.seen_ball &= ~mask
        self.arrived &= ~mask

    def teleported(self, mask: torch.Tensor, pos_xy: torch.Tensor) -> None:
        """The robots of ``mask`` were moved to ``pos_xy`` (N, 2) between steps: no speed from it."""
        xp = self._xp
        if self.last_xy is not None:
            self.last_xy = xp.where(mask[:, None], pos_xy, self.last_xy)

    def update(self, ball_live: torch.Tensor, pos_xy: torch.Tensor, yaw: torch.Tensor,
               home_xy: torch.Tensor, home_yaw: torch.Tensor) -> torch.Tensor:
        """(N,) the mode for this step's action; see the class docstring for the rules."""
        xp = self._xp
        speed = (xp.zeros_like(yaw) if self.last_xy is None
                 else _norm(pos_xy - self.last_xy) / self.dt)
        self.last_xy = pos_xy + 0.0  # a copy
        self.since_ball = xp.where(ball_live, xp.zeros_like(self.since_ball), self.since_ball + self.dt)
        self.seen_ball |= ball_live
        passed = self.seen_ball & ~ball_live & (self.since_ball >= PASSED_S - 1e-9)
        home = at_home(pos_xy, yaw, speed, home_xy, home_yaw)
        if self.handover == "throw":
            to_walk = (self.mode == DODGE) & passed
            to_dodge = (self.mode == WALK) & ball_live
            self.weight = xp.where(to_dodge, xp.ones_like(self.weight), self.weight)  # no blend
            dyaw = abs(xp.arctan2(xp.sin(yaw - home_yaw), xp.cos(yaw - home_yaw)))
            drifted = (_norm(pos_xy - home_xy) > 2 * HOME_POS) | (dyaw > 2 * HOME_YAW)
            walking = (self.mode == WALK) & ~to_dodge
            self.arrived = walking & ((self.arrived & ~drifted) | home)
        else:
            to_walk = (self.mode == DODGE) & passed & ~home
            to_dodge = (self.mode == WALK) & home
        self.seen_ball &= ~((self.mode == DODGE) & passed)
        self.mode = xp.where(to_walk, WALK, xp.where(to_dodge, DODGE, self.mode))
        return self.mode

    def force(self, mask: torch.Tensor, mode: int) -> None:
        """Put the robots of ``mask`` (N,) in ``mode`` now."""
        xp = self._xp
        self.mode = xp.where(mask, mode, self.mode)

    def command(self, pos_xy: torch.Tensor, yaw: torch.Tensor, home_xy: torch.Tensor,
                home_yaw: torch.Tensor) -> torch.Tensor:
        """(N, 3) the walk policy's command: toward the station while walking (under ``throw``
        zero once it has arrived), zero while dodging."""
        xp = self._xp
        cmd = goto_command(pos_xy, yaw, home_xy, home_yaw)
        walking = (self.mode == WALK) & ~self.arrived
        return xp.where(walking[:, None], cmd, xp.zeros_like(cmd))

    def mix(self, a_dodge: torch.Tensor, a_walk: torch.Tensor) -> torch.Tensor:
        """(N, 29) this step's action: the weights move one step toward each robot's mode first."""
        xp = self._xp
        toward = xp.where(self.mode == DODGE, 1.0, -1.0)
        self.weight = (self.weight + toward * self.dt / BLEND_S).clip(0.0, 1.0)
        w = self.weight[:, None]
        return w * a_dodge + (1 - w) * a_walk
