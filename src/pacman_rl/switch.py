"""The walk ↔ dodge switch and the go-to controller, one definition for every user.

Owns the body-frame twist command toward a station (``goto_command``: the training env's
walk-home worlds, the deployment regime and the deploy loop), the station test (one set of
tolerances), the "ball passed" test, and the 0.5 s joint-target blend between the two policies
(``ModeSwitch``, batched over N robots: the benchmark's worlds, or the one robot of the deploy
loop). Pure torch; it must not import the simulator, so the robot's computer runs it.
"""

from __future__ import annotations

import math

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


def goto_command(pos_xy: torch.Tensor, yaw: torch.Tensor, home_xy: torch.Tensor, home_yaw: torch.Tensor,
                 gain: float = GOTO_GAIN, heading_gain: float = GOTO_HEADING_GAIN, limits=GOTO_LIMITS,
                 max_speed: float = math.inf) -> torch.Tensor:
    """(N, 3) body-frame twist (vx, vy, ωz) toward the station: proportional on the position error
    (heading frame) and on the heading error, clipped per axis to ``limits`` (a tuple, or a (3,)
    tensor on the device so a step makes no host copy) and the linear part's norm to ``max_speed``."""
    err = home_xy - pos_xy
    c, s = torch.cos(yaw), torch.sin(yaw)
    ex, ey = c * err[:, 0] + s * err[:, 1], -s * err[:, 0] + c * err[:, 1]
    dyaw = torch.atan2(torch.sin(home_yaw - yaw), torch.cos(home_yaw - yaw))
    cmd = torch.stack([gain * ex, gain * ey, heading_gain * dyaw], dim=-1)
    lim = limits if torch.is_tensor(limits) else torch.tensor(limits, device=cmd.device, dtype=cmd.dtype)
    cmd = torch.maximum(torch.minimum(cmd, lim), -lim)
    if math.isfinite(max_speed):
        speed = cmd[:, :2].norm(dim=-1, keepdim=True)
        cmd = torch.cat([cmd[:, :2] * (max_speed / speed.clamp_min(max_speed)), cmd[:, 2:]], dim=-1)
    return cmd


def at_home(pos_xy: torch.Tensor, yaw: torch.Tensor, speed: torch.Tensor, home_xy: torch.Tensor,
            home_yaw: torch.Tensor) -> torch.Tensor:
    """(N,) bool: at the station, facing its heading, and (nearly) still."""
    dyaw = torch.atan2(torch.sin(yaw - home_yaw), torch.cos(yaw - home_yaw)).abs()
    return ((pos_xy - home_xy).norm(dim=-1) < HOME_POS) & (dyaw < HOME_YAW) & (speed < STILL_SPEED)


class ModeSwitch:
    """Which policy drives each of N robots, and the blend of their joint targets.

    ``update`` once per control step with the base pose: dodge → walk once a throw has passed (a
    ball was live and has not been for ``PASSED_S``) and the robot is away from its station; walk →
    dodge once it is at the station (``at_home``, the speed taken from the pose's change since the
    last update, so any pose source will do). ``force`` sets modes from outside (a protocol's
    time-out), ``teleported`` forgets the last pose (a respawn).
    ``mix`` moves each robot's dodge weight toward its mode by ``dt / BLEND_S`` per step and
    combines two action batches with it.
    """

    def __init__(self, n: int, dt: float, device="cpu"):
        self.dt = dt
        self.mode = torch.full((n,), DODGE, dtype=torch.long, device=device)
        self.weight = torch.ones(n, device=device)
        """(N,) weight of the dodge policy's action (1: dodge alone, 0: walk alone)."""
        self.since_ball = torch.zeros(n, device=device)
        self.seen_ball = torch.zeros(n, dtype=torch.bool, device=device)
        self.last_xy: torch.Tensor | None = None

    def teleported(self, mask: torch.Tensor, pos_xy: torch.Tensor) -> None:
        """The robots of ``mask`` were moved to ``pos_xy`` (N, 2) between steps: no speed from it."""
        if self.last_xy is not None:
            self.last_xy = torch.where(mask.unsqueeze(-1), pos_xy, self.last_xy)

    def update(self, ball_live: torch.Tensor, pos_xy: torch.Tensor, yaw: torch.Tensor,
               home_xy: torch.Tensor, home_yaw: torch.Tensor) -> torch.Tensor:
        """(N,) the mode after this step's state; see the class docstring for the rules."""
        speed = (torch.zeros_like(yaw) if self.last_xy is None
                 else (pos_xy - self.last_xy).norm(dim=-1) / self.dt)
        self.last_xy = pos_xy.clone()
        self.since_ball = torch.where(ball_live, torch.zeros_like(self.since_ball), self.since_ball + self.dt)
        self.seen_ball |= ball_live
        passed = self.seen_ball & ~ball_live & (self.since_ball >= PASSED_S - 1e-9)
        home = at_home(pos_xy, yaw, speed, home_xy, home_yaw)
        to_walk = (self.mode == DODGE) & passed
        to_dodge = (self.mode == WALK) & home
        self.seen_ball &= ~to_walk
        self.mode = torch.where(to_walk & ~home, WALK, torch.where(to_dodge, DODGE, self.mode))
        return self.mode

    def force(self, mask: torch.Tensor, mode: int) -> None:
        """Put the robots of ``mask`` (N,) in ``mode`` now."""
        self.mode = torch.where(mask, mode, self.mode)

    def command(self, pos_xy: torch.Tensor, yaw: torch.Tensor, home_xy: torch.Tensor,
                home_yaw: torch.Tensor) -> torch.Tensor:
        """(N, 3) the walk policy's command: toward the station while walking, zero while dodging."""
        cmd = goto_command(pos_xy, yaw, home_xy, home_yaw)
        return torch.where((self.mode == WALK).unsqueeze(-1), cmd, torch.zeros_like(cmd))

    def mix(self, a_dodge: torch.Tensor, a_walk: torch.Tensor) -> torch.Tensor:
        """(N, 29) this step's action: the weights move one step toward each robot's mode first."""
        toward = torch.where(self.mode == DODGE, 1.0, -1.0)
        self.weight = (self.weight + toward * self.dt / BLEND_S).clamp(0.0, 1.0)
        w = self.weight.unsqueeze(-1)
        return w * a_dodge + (1 - w) * a_walk
