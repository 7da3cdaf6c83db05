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
        w, n = self.cfg.env.walk, self.num_envs
        u = torch.rand(n, 5, generator=self.gen, device=self.device)
        lo, hi = self._command_range
        cmd = lo + (hi - lo) * u[:, :3]
        cmd = torch.where((u[:, 3] < w.still_fraction).unsqueeze(-1), torch.zeros_like(cmd), cmd)
        t0, t1 = w.resample_time
        self.commands.copy_(torch.where(mask.unsqueeze(-1), cmd, self.commands))
        self._command_timer.copy_(torch.where(mask, t0 + (t1 - t0) * u[:, 4], self._command_timer))

    def _update_commands(self, reset: torch.Tensor, tick: bool = True) -> None:
        """A new command where the episode restarts or the current one has run its time
        (``tick``: a control step has passed since the last call)."""
        if self._command_timer is None:  # first call, from __init__ (eager): allocate once
            w = self.cfg.env.walk
            self._command_timer = torch.zeros(self.num_envs, device=self.device)
            self._command_range = torch.tensor([[w.lin_vel_x[0], w.lin_vel_y[0], w.ang_vel_z[0]],
                                                [w.lin_vel_x[1], w.lin_vel_y[1], w.ang_vel_z[1]]], device=self.device)
        if tick:
            self._command_timer -= self.dt
        self._draw_commands(reset | (self._command_timer <= 0.0))
