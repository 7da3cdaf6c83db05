"""The reward table of SPEC §7: one small pure function of tensors per row; and the fall test of
SPEC §4 (``fall_state``), which the fall row, the terminations and the simulated deploy robot read,
with what counts as one fall (``fall_onset``).

Each function returns an unweighted (N,) term; ``DodgeEnv`` multiplies it by its weight from
``RewardCfg`` and by the control step. The barrier rows (Link-CBF, Joint-CBF) live with the
barrier kernels and AMP style with the discriminator; the environment adds them in the same sum.
"""

from __future__ import annotations

import math

import torch

from pacman_rl.config import EnvCfg


def distance_to_core(ball_pos_w: torch.Tensor, pelvis_pos_w: torch.Tensor, pelvis_vel_xy: torch.Tensor) -> torch.Tensor:
    """0.9 (1 − e^{−0.3‖p_b − p_pelvis‖}) + 0.1 e^{−‖v_xy‖²}: keep the ball away from the core, calmly."""
    d = torch.linalg.norm(ball_pos_w - pelvis_pos_w, dim=-1)
    return 0.9 * (1.0 - torch.exp(-0.3 * d)) + 0.1 * torch.exp(-pelvis_vel_xy.square().sum(-1))


def station_hold(pelvis_xy: torch.Tensor, home_xy: torch.Tensor, sigma: float) -> torch.Tensor:
    """e^{−d_home² / σ²}: stay near the spawn point."""
    return torch.exp(-(pelvis_xy - home_xy).square().sum(-1) / sigma**2)


def stillness_when_safe(throw_active: torch.Tensor, pelvis_vel_xy: torch.Tensor) -> torch.Tensor:
    """(1 − 𝟙[throw]) e^{−2‖v_xy‖²}: stand still while no ball is in flight."""
    return (~throw_active).float() * torch.exp(-2.0 * pelvis_vel_xy.square().sum(-1))


def action_rate(action: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
    """‖a_t − a_{t−1}‖²."""
    return (action - last_action).square().sum(-1)


def action_rate_when_safe(throw_active: torch.Tensor, action: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
    """(1 − 𝟙[throw]) ‖a_t − a_{t−1}‖²."""
    return (~throw_active).float() * action_rate(action, last_action)


def base_height(pelvis_z: torch.Tensor, target: float, sigma: float) -> torch.Tensor:
    """e^{−(z_des − z)² / σ²}."""
    return torch.exp(-(target - pelvis_z).square() / sigma**2)


def angular_stability(ang_vel_b: torch.Tensor) -> torch.Tensor:
    """e^{−‖ω_xy‖² / π²}: little roll and pitch rate."""
    return torch.exp(-ang_vel_b[:, :2].square().sum(-1) / math.pi**2)


def joint_acceleration(joint_acc: torch.Tensor) -> torch.Tensor:
    """‖q̈‖²."""
    return joint_acc.square().sum(-1)


def joint_limit_violation(joint_pos: torch.Tensor, soft_lower: torch.Tensor, soft_upper: torch.Tensor) -> torch.Tensor:
    """Σ_j [q_j − q_hi]₊ + [q_lo − q_j]₊ against the soft limits."""
    return ((joint_pos - soft_upper).clamp(min=0) + (soft_lower - joint_pos).clamp(min=0)).sum(-1)


def foot_slip(foot_contact: torch.Tensor, foot_vel_xy: torch.Tensor) -> torch.Tensor:
    """Σ over feet in contact of ‖v_foot,xy‖²: (N, 2) contacts, (N, 2, 2) velocities."""
    return (foot_contact.float() * foot_vel_xy.square().sum(-1)).sum(-1)


def track_lin_vel(command: torch.Tensor, base_lin_vel_b: torch.Tensor, sigma: float) -> torch.Tensor:
    """exp(−‖v*_xy − v_xy‖² / σ), body frame: (N, 3) command (vx, vy, ωz), (N, 3) velocity."""
    return torch.exp(-(command[:, :2] - base_lin_vel_b[:, :2]).square().sum(-1) / sigma)


def track_ang_vel(command: torch.Tensor, base_ang_vel_b: torch.Tensor, sigma: float) -> torch.Tensor:
    """exp(−(ω*_z − ω_z)² / σ)."""
    return torch.exp(-(command[:, 2] - base_ang_vel_b[:, 2]).square() / sigma)


def self_collision(self_contacts: torch.Tensor) -> torch.Tensor:
    """Number of self-contacts above the force threshold."""
    return self_contacts.float()


def fall_state(pelvis_z: torch.Tensor, gravity_b: torch.Tensor, collapse_time: torch.Tensor, dt: float,
               cfg: EnvCfg) -> tuple[torch.Tensor, torch.Tensor]:
    """SPEC §4 fall: tilt beyond ``fall_tilt``, pelvis below ``fall_height``, or below
    ``collapse_height`` for longer than ``collapse_time``. Returns (fall (N,), new collapse timer (N,))."""
    low = pelvis_z < cfg.collapse_height
    collapse_time = torch.where(low, collapse_time + dt, torch.zeros_like(collapse_time))
    tilted = -gravity_b[:, 2] < math.cos(math.radians(cfg.fall_tilt))
    # compare in control steps so that 0.3 s is 15 steps exactly, not a float rounding of it
    sustained = torch.round(collapse_time / dt) > round(cfg.collapse_time / dt)
    return tilted | (pelvis_z < cfg.fall_height) | sustained, collapse_time


def fall_onset(fallen, was_fallen):
    """One fall event per fall: the step the fall state rises (``fallen`` and not ``was_fallen``,
    bool tensors or arrays of one shape). A robot lying on the floor has fallen once; it falls
    again only after it is back up. The environment ends an episode at its fall and respawns the
    robot, so each fall it reports is an onset (the benchmark counts those); the deploy loop's
    robot stays down, so the loop counts onsets."""
    return fallen & ~was_fallen
