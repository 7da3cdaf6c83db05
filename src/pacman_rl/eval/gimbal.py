"""How well a gimbal aim keeps the ball in view: the oracle's and the tracker's on seeded throws.

Owns one measurement (``measure_aim``, ``scripts/bench_tracker.py``, the test of the tracker): the
benchmark's reset-regime throws at a frozen robot (the statue: its gimbal alone moves), the
gimbal aimed by ``env.gimbal_aim``, and per throw the control steps from the ball's first sight
to its arrival, each counted in view where the ball reaches into the gimbal camera's view
(``estimator.in_view`` of the sphere: part of it projects inside the image; ``whole_ball=False``:
its centre; occlusion by the robot's own arm not counted out), in the poses the frame of that
step is rendered from. First sight:
the first frame after the launch with the ball in view. Arrival: the throw's planned flight time
(the ball at its aim point, the robot's base) or its first contact with the robot, whichever
comes first. It changes nothing in the env and knows nothing of policies.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from pacman_rl.envs.dodge import TRIAL_STEPS
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.estimator import CameraModel, in_view


@dataclass
class AimResult:
    """The in-view share of one aim over a throw set."""

    aim: str
    throws: int
    seen: int
    """Throws whose ball came into view before its arrival."""
    steps: int
    """Control steps from first sight to arrival, over the seen throws."""
    in_view: int
    """Of those, the steps with the ball in view."""
    per_throw: list[float]
    """Each seen throw's in-view share."""
    first_sight_s: float
    """Mean time from launch to first sight, s."""
    pitch_range_deg: tuple[float, float]
    """Lowest and highest gimbal angle reached during the windows, degrees about the mount."""

    @property
    def share(self) -> float:
        return self.in_view / max(self.steps, 1)

    def summary(self) -> str:
        worst = min(self.per_throw) if self.per_throw else float("nan")
        return (f"{self.aim}: ball in view on {self.in_view}/{self.steps} = {100 * self.share:.1f}% of the steps "
                f"from first sight to arrival ({self.seen}/{self.throws} throws seen, first sight "
                f"{1e3 * self.first_sight_s:.0f} ms after launch, worst throw {100 * worst:.0f}%, gimbal "
                f"{self.pitch_range_deg[0]:+.1f}..{self.pitch_range_deg[1]:+.1f}°)")


def measure_aim(aim: str, throws_n: int = 100, seed: int = 0, device: str = "cpu", overrides=(),
                whole_ball: bool = True) -> AimResult:
    """The in-view share of ``aim`` (``oracle`` | ``tracker``) on ``throws_n`` seeded throws (one
    world each), ``overrides`` (``key=value``) applied to the benchmark's env config."""
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.eval.trials import SETTLE_STEPS, PolicyAdapter, eval_config

    policy = PolicyAdapter("statue", "gimbal", gimbal_aim=aim)
    cfg = eval_config(policy, throws_n, device, seed, overrides)
    env = DodgeEnv(cfg, freeze_robot=True)
    n, sim, ix = throws_n, env.sim, env.sim.index
    throws = seeded_throws(n, seed)
    env.set_throw_schedule(throws.index(torch.arange(n).unsqueeze(1)), torch.full((n, 1), SETTLE_STEPS * env.dt))
    env.reset_all()
    camera = CameraModel(16, 9, cfg.sim.camera_fovy)  # the field of view; the resolution does not matter
    launched = torch.zeros(n, dtype=torch.bool, device=env.device)
    arrived = torch.zeros_like(launched)
    seen = torch.zeros_like(launched)
    first_sight = torch.zeros(n, device=env.device)
    steps = torch.zeros(n, dtype=torch.long, device=env.device)
    visible = torch.zeros_like(steps)
    lo, hi = torch.full((n,), torch.inf), torch.full((n,), -torch.inf)
    zero = torch.zeros(n, 29, device=env.device)
    for _ in range(SETTLE_STEPS + TRIAL_STEPS):
        env.step(zero)
        launched |= env.launcher.launched
        flying = launched & ~arrived
        # the poses the frame of this step is rendered from (after the step's writes and forward pass)
        cam_rot = sim.cam_xmat[:, ix.camera].reshape(-1, 3, 3)
        view = in_view(sim.xpos[:, ix.ball_body], sim.cam_xpos[:, ix.camera], cam_rot, camera,
                       sim.ball_radius if whole_ball else 0.0)
        arrived |= flying & ((env.launcher.flight_elapsed >= env.launcher.flight_time - 1e-6) | env.last_hit)
        window = flying & ~arrived
        first = window & ~seen & view
        first_sight = torch.where(first, env.launcher.flight_elapsed, first_sight)
        seen |= first
        counted = window & seen
        steps += counted.long()
        visible += (counted & view).long()
        angle = env.perception.gimbal_angle()[:, 0].cpu()
        lo = torch.where(counted.cpu(), torch.minimum(lo, angle), lo)
        hi = torch.where(counted.cpu(), torch.maximum(hi, angle), hi)
        if bool(arrived.all()):
            break
    k = seen.cpu()
    deg = 180.0 / torch.pi
    return AimResult(aim, n, int(k.sum()), int(steps.sum()), int(visible.sum()),
                     (visible[k] / steps[k].clamp(min=1)).tolist(),
                     float(first_sight[k].mean()) if k.any() else float("nan"),
                     (float(lo[k].min() * deg), float(hi[k].max() * deg)) if k.any() else (0.0, 0.0))
