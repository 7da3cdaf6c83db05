"""WalkEnv: velocity-command locomotion on flat ground, the deployment regime's walk policy.

The same robot, simulator, 384-input proprioceptive layout (now with a non-zero body-frame twist
command) and regularising reward rows as ``DodgeEnv``; no balls, no perception part. Owns only
what differs: the command sampler and the two tracking rewards (``rewards.track_*`` with the
walk's own weights and length scale, in every world).
"""

from __future__ import annotations

import torch

from pacman_rl.config import Config
from pacman_rl.envs import rewards as R
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.rotations import rotate_inverse

WALK_ROWS = ("base_height", "angular_stability", "fall", "joint_acceleration", "joint_limit", "action_rate",
             "foot_slip", "self_collision")
"""The rows of the dodge reward table that also regularise walking."""


def command_ranges(cfg, device=None) -> torch.Tensor:
    """(2, 3) the low and high (vx, vy, ωz) of ``cfg`` (``env.walk``): made once, on the device a
    captured step draws on (no host copy inside it)."""
    return torch.tensor([[cfg.lin_vel_x[0], cfg.lin_vel_y[0], cfg.ang_vel_z[0]],
                         [cfg.lin_vel_x[1], cfg.lin_vel_y[1], cfg.ang_vel_z[1]]], device=device)


def walk_commands(u: torch.Tensor, ranges: torch.Tensor, cfg) -> tuple[torch.Tensor, torch.Tensor]:
    """Velocity commands from uniforms ``u`` (..., 5) in [0, 1): (..., 3) body-frame (vx, vy, ωz)
    within ``ranges`` (``command_ranges``), zero for a ``cfg.still_fraction`` share (``env.walk``),
    and (...,) how long each is held (``cfg.resample_time``), s. The walk env, the hand-over worlds
    that wander (``env.handover.wander_fraction``) and the walking regime draw their commands here."""
    lo, hi = ranges
    cmd = lo + (hi - lo) * u[..., :3]
    cmd = torch.where((u[..., 3] < cfg.still_fraction).unsqueeze(-1), torch.zeros_like(cmd), cmd)
    t0, t1 = cfg.resample_time
    return cmd, t0 + (t1 - t0) * u[..., 4]


class WalkEnv(DodgeEnv):
    """Track (vx, vy, ωz) commands resampled every few seconds; zero commands mean stand still."""

    def __init__(self, cfg: Config, **kwargs):
        if cfg.env.perception != "none":
            raise ValueError(f"env.task=walk: env.perception must be 'none' (got {cfg.env.perception!r})")
        self._command_timer = None
        super().__init__(cfg, **kwargs)

    def _reward_table(self):
        table = super()._reward_table()
        w = self.cfg.env.walk
        out = {name: table[name] for name in WALK_ROWS}
        out["track_lin_vel"] = (w.track_lin_vel, lambda s: R.track_lin_vel(
            self.commands, rotate_inverse(s["quat"], s["base_lin_vel_w"]), w.tracking_sigma))
        out["track_ang_vel"] = (w.track_ang_vel, lambda s: R.track_ang_vel(
            self.commands, s["base_ang_vel_b"], w.tracking_sigma))
        return out

    def _draw_commands(self, mask: torch.Tensor) -> None:
        cmd, hold = walk_commands(torch.rand(self.num_envs, 5, generator=self.gen, device=self.device),
                                  self._command_range, self.cfg.env.walk)
        self.commands.copy_(torch.where(mask.unsqueeze(-1), cmd, self.commands))
        self._command_timer.copy_(torch.where(mask, hold, self._command_timer))

    def _update_commands(self, reset: torch.Tensor, tick: bool = True) -> None:
        """A new command where the episode restarts or the current one has run its time
        (``tick``: a control step has passed since the last call)."""
        if self._command_timer is None:  # first call, from __init__ (eager): allocate once
            self._command_timer = torch.zeros(self.num_envs, device=self.device)
            self._command_range = command_ranges(self.cfg.env.walk, self.device)
        if tick:
            self._command_timer -= self.dt
        self._draw_commands(reset | (self._command_timer <= 0.0))
