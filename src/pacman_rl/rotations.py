"""Batched rotation and rigid-body helpers on torch tensors (quaternions are w x y z, MuJoCo's order)."""

from __future__ import annotations

import numpy as np
import torch


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(…, 4) unit quaternions → (…, 3, 3) rotation matrices (body → world)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def rotate_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Express world vectors ``v`` (…, 3) in the frame of orientation ``q`` (…, 4): Rᵀ v."""
    return (quat_to_matrix(q).transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)


def projected_gravity(q):
    """Unit gravity direction (0, 0, −1) in the body frame of ``q`` (…, 4) → (…, 3): torch tensors,
    or numpy arrays (one robot's deploy loop)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xp = np if isinstance(q, np.ndarray) else torch
    return xp.stack([2 * (w * y - x * z), -2 * (y * z + w * x), -(1 - 2 * (x * x + y * y))], -1)


def yaw_of(q: torch.Tensor) -> torch.Tensor:
    """Heading (rotation about world z) of ``q`` (…, 4) → (…,) rad: torch tensors, or numpy arrays
    (one robot's deploy loop)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xp = np if isinstance(q, np.ndarray) else torch
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def rotate_yaw_inverse(v: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Express world vectors (…, 3) in the heading frame of ``yaw`` (…,)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    x, y, z = v.unbind(-1)
    return torch.stack([c * x + s * y, -s * x + c * y, z], dim=-1)


def yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    """Quaternion (…, 4) of a rotation by ``yaw`` about world z."""
    half = 0.5 * yaw
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b of (…, 4) quaternions (the rotation b, then a)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def matrix_to_6d(r: torch.Tensor) -> torch.Tensor:
    """(…, 3, 3) → (…, 6): the first two columns, the continuous 6-D rotation representation."""
    return torch.cat([r[..., :, 0], r[..., :, 1]], dim=-1)


def velocity_at(cvel: torch.Tensor, point_w: torch.Tensor, com_w: torch.Tensor) -> torch.Tensor:
    """World linear velocity (…, 3) of a body-fixed point from MuJoCo's com-based ``cvel`` (…, 6:
    angular, linear at ``com_w``, the subtree com of the body's root): v = v_com + ω × (p − com)."""
    return cvel[..., 3:] + torch.cross(cvel[..., :3], point_w - com_w, dim=-1)
