"""Is a clip physically plausible for the G1? Per-clip metrics against thresholds stated here.

The checks are kinematic (a clip has no forces): joint limits of the model, stance feet flat and
not sliding, no foot collision capsule (group 3 geoms of the ankle_roll links) below the floor,
bounded joint speed and acceleration, no long airborne phase, and the zero-moment point of the
centre-of-mass motion inside the support polygon of the feet in contact (dynamic balance). This module owns the
thresholds and the foot geometry they are measured on; it must not modify clips.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from pacman_rl.motions.clip import MotionClip, body_index, finite_difference, quat_to_matrix, robot_index, robot_model
from pacman_rl.robot import g1

GRAVITY = 9.81
"""m/s²"""

MAX_LIMIT_VIOLATION = 1e-4
"""Largest allowed excursion of a joint past its MJCF range, rad (float32 rounding only)."""
MAX_STANCE_SLIP = 0.01
"""Largest horizontal drift of a foot while it stays in contact, m."""
MIN_FOOT_HEIGHT = -0.001
"""Lowest allowed point of any foot collision capsule, m above the floor (1 mm numerical slack)."""
MAX_STANCE_TILT = 0.02
"""Largest tilt of a foot's sole from the floor plane while in contact, rad (feet flat)."""
MAX_JOINT_SPEED = 12.0
"""Largest joint speed, rad/s (the G1's motors reach ≈ 20–30 rad/s unloaded)."""
MAX_JOINT_ACC = 400.0
"""Largest joint acceleration (finite differences of joint_vel), rad/s²."""
MAX_AIRBORNE_TIME = 0.4
"""Longest phase with neither foot in contact, s (a small leap is ≈ 0.2 s)."""
CONTACT_HEIGHT = 0.005
"""A foot whose lowest capsule point is below this height is in contact, m."""
ZMP_STENCIL = 0.04
"""Half width of the CoM acceleration stencil of the ZMP, s (see ``zero_moment_point``)."""
MAX_ZMP_OUTSIDE = 0.02
"""Largest distance of the zero-moment point outside the support polygon while in contact, m
(the ZMP of the centre-of-mass motion, angular momentum about the CoM neglected)."""


@dataclass(frozen=True)
class FootCapsules:
    """The collision capsules of one foot in its ankle_roll body frame."""

    center_b: np.ndarray
    """(K, 3) capsule centres, m."""
    axis_b: np.ndarray
    """(K, 3) unit capsule axes."""
    half_length: np.ndarray
    """(K,) half lengths of the cylinder parts, m."""
    radius: np.ndarray
    """(K,) radii, m."""

    def sole_points_xy(self, pos_w: np.ndarray, quat_w: np.ndarray) -> np.ndarray:
        """(2K, 2) horizontal capsule end points of one foot pose (3,), (4,): the footprint's corners."""
        rot = quat_to_matrix(quat_w)
        ends = np.concatenate([self.center_b + self.axis_b * self.half_length[:, None],
                               self.center_b - self.axis_b * self.half_length[:, None]])
        return (pos_w + ends @ rot.T)[:, :2]

    def lowest_z(self, pos_w: np.ndarray, quat_w: np.ndarray) -> np.ndarray:
        """Height of the lowest capsule point for foot poses (…, 3), (…, 4) → (…,)."""
        rot = quat_to_matrix(quat_w)  # (…, 3, 3)
        center_z = pos_w[..., None, 2] + np.einsum("...j,kj->...k", rot[..., 2, :], self.center_b)
        axis_z = np.einsum("...j,kj->...k", rot[..., 2, :], self.axis_b)
        return np.min(center_z - np.abs(axis_z) * self.half_length - self.radius, axis=-1)


@functools.cache
def foot_capsules() -> tuple[FootCapsules, FootCapsules]:
    """Collision capsules of the left and right foot (``g1.FOOT_BODIES``) of the project's model."""
    m = robot_model()
    out = []
    for geoms in robot_index().foot_geoms:
        caps = [g for g in geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        axes = []
        for g in caps:
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, m.geom_quat[g])
            axes.append(mat.reshape(3, 3)[:, 2])
        out.append(FootCapsules(center_b=m.geom_pos[caps].copy(), axis_b=np.array(axes),
                                half_length=m.geom_size[caps, 1].copy(), radius=m.geom_size[caps, 0].copy()))
    return out[0], out[1]


def foot_heights(clip: MotionClip) -> np.ndarray:
    """(T, 2) lowest collision-capsule point of the left and right foot above the floor, m."""
    heights = []
    for caps, name in zip(foot_capsules(), g1.FOOT_BODIES):
        b = body_index(name)
        heights.append(caps.lowest_z(clip.body_pos_w[:, b], clip.body_quat_w[:, b]))
    return np.stack(heights, axis=-1)


def center_of_mass(clip: MotionClip) -> np.ndarray:
    """(T, 3) centre of mass of the robot from the clip's body poses and the model's inertials."""
    m = robot_model()
    bodies = robot_index().robot_bodies
    mass = m.body_mass[bodies]  # (B,)
    com_b = m.body_ipos[bodies]  # (B, 3) body-frame centres of mass
    rot = quat_to_matrix(clip.body_quat_w)  # (T, B, 3, 3)
    com_w = clip.body_pos_w + np.einsum("tbij,bj->tbi", rot, com_b)
    return np.einsum("tbi,b->ti", com_w, mass) / mass.sum()


def zero_moment_point(com: np.ndarray, dt: float) -> np.ndarray:
    """(T, 2) ZMP on the floor of a (T, 3) CoM path: c_xy − c_z c̈_xy / (g + c̈_z) (no angular momentum).

    c̈ is the central second difference over ±``ZMP_STENCIL`` s (the end frames use the nearest
    full stencil): at 50 Hz a 0.1 mm wobble of the CoM between single frames would otherwise move
    the ZMP by centimetres, far beyond what a real robot's ankles and actuators follow.
    """
    k = max(1, int(round(ZMP_STENCIL / dt)))
    acc = np.empty_like(com)
    acc[k:-k] = (com[2 * k:] - 2.0 * com[k:-k] + com[:-2 * k]) / (k * dt) ** 2
    acc[:k], acc[-k:] = acc[k], acc[-k - 1]
    return com[:, :2] - com[:, 2:3] * acc[:, :2] / (GRAVITY + acc[:, 2:3])


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (H, 2) of (N, 2) points (monotone chain)."""
    pts = sorted(map(tuple, np.round(points, 12)))

    def half(seq):
        out: list = []
        for p in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1])


def distance_outside(point: np.ndarray, hull: np.ndarray) -> float:
    """Distance of ``point`` (2,) outside the convex polygon ``hull`` (H, 2, CCW); 0 inside."""
    a, b = hull, np.roll(hull, -1, axis=0)
    edge = b - a
    cross = edge[:, 0] * (point[1] - a[:, 1]) - edge[:, 1] * (point[0] - a[:, 0])
    if np.all(cross >= 0):
        return 0.0
    u = np.clip(np.einsum("ij,ij->i", point - a, edge) / np.einsum("ij,ij->i", edge, edge), 0.0, 1.0)
    return float(np.min(np.linalg.norm(a + u[:, None] * edge - point, axis=-1)))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where the boolean (T,) mask is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))


@dataclass(frozen=True)
class Plausibility:
    """The plausibility metrics of one clip (see the module constants for the thresholds)."""

    name: str
    duration: float
    """s"""
    max_limit_violation: float
    """rad past the joint range"""
    max_stance_slip: float
    """m of horizontal foot drift during one contact"""
    min_foot_height: float
    """m, lowest foot capsule point over the clip"""
    max_stance_tilt: float
    """rad, sole tilt while in contact"""
    max_joint_speed: float
    """rad/s"""
    max_joint_acc: float
    """rad/s²"""
    max_airborne_time: float
    """s with neither foot in contact"""
    max_zmp_outside: float
    """m of the ZMP outside the support polygon of the feet in contact"""

    def failures(self) -> list[str]:
        """One short line per failed check (empty when the clip passes)."""
        checks = [
            ("max_limit_violation", self.max_limit_violation <= MAX_LIMIT_VIOLATION, f"> {MAX_LIMIT_VIOLATION}"),
            ("max_stance_slip", self.max_stance_slip <= MAX_STANCE_SLIP, f"> {MAX_STANCE_SLIP}"),
            ("min_foot_height", self.min_foot_height >= MIN_FOOT_HEIGHT, f"< {MIN_FOOT_HEIGHT}"),
            ("max_stance_tilt", self.max_stance_tilt <= MAX_STANCE_TILT, f"> {MAX_STANCE_TILT}"),
            ("max_joint_speed", self.max_joint_speed <= MAX_JOINT_SPEED, f"> {MAX_JOINT_SPEED}"),
            ("max_joint_acc", self.max_joint_acc <= MAX_JOINT_ACC, f"> {MAX_JOINT_ACC}"),
            ("max_airborne_time", self.max_airborne_time <= MAX_AIRBORNE_TIME, f"> {MAX_AIRBORNE_TIME}"),
            ("max_zmp_outside", self.max_zmp_outside <= MAX_ZMP_OUTSIDE, f"> {MAX_ZMP_OUTSIDE}"),
        ]
        return [f"{self.name}: {key} = {getattr(self, key):.4g} {limit}" for key, ok, limit in checks if not ok]

    @property
    def passed(self) -> bool:
        return not self.failures()

    def as_dict(self) -> dict:
        return {**asdict(self), "passed": self.passed}

    HEADER = (f"{'clip':<16}{'dur s':>7}{'limit rad':>11}{'slip m':>9}{'min foot m':>12}{'tilt rad':>10}"
              f"{'max qd':>9}{'max qdd':>9}{'air s':>7}{'zmp out m':>11}  result")

    def row(self) -> str:
        """One table line (columns as ``Plausibility.HEADER``)."""
        return (f"{self.name:<16}{self.duration:>7.2f}{self.max_limit_violation:>11.1e}{self.max_stance_slip:>9.5f}"
                f"{self.min_foot_height:>12.5f}{self.max_stance_tilt:>10.5f}{self.max_joint_speed:>9.2f}"
                f"{self.max_joint_acc:>9.1f}{self.max_airborne_time:>7.2f}{self.max_zmp_outside:>11.4f}"
                f"  {'pass' if self.passed else 'FAIL'}")


def check_clip(clip: MotionClip) -> Plausibility:
    """The plausibility metrics of ``clip`` (any frame rate; the project's G1 bodies)."""
    lo, hi = robot_index().joint_range.T
    q = clip.joint_pos
    violation = float(np.max(np.maximum(np.maximum(lo - q, q - hi), 0.0)))

    heights = foot_heights(clip)  # (T, 2)
    contact = heights < CONTACT_HEIGHT
    slip, tilt = 0.0, 0.0
    for k, name in enumerate(g1.FOOT_BODIES):
        b = body_index(name)
        xy = clip.body_pos_w[:, b, :2]
        up_z = quat_to_matrix(clip.body_quat_w[:, b])[:, 2, 2]  # z of the sole normal
        for start, stop in _runs(contact[:, k]):
            slip = max(slip, float(np.max(np.linalg.norm(xy[start:stop] - xy[start], axis=-1))))
            tilt = max(tilt, float(np.max(np.arccos(np.clip(up_z[start:stop], -1.0, 1.0)))))
    airborne = max((stop - start for start, stop in _runs(~contact.any(axis=1))), default=0) / clip.fps

    zmp = zero_moment_point(center_of_mass(clip), clip.dt)
    zmp_out = 0.0
    caps = foot_capsules()
    feet = [body_index(name) for name in g1.FOOT_BODIES]
    for t in range(clip.num_frames):
        points = [caps[k].sole_points_xy(clip.body_pos_w[t, b], clip.body_quat_w[t, b])
                  for k, b in enumerate(feet) if contact[t, k]]
        if points:
            zmp_out = max(zmp_out, distance_outside(zmp[t], _convex_hull(np.concatenate(points))))

    acc = finite_difference(clip.joint_vel, clip.dt)
    return Plausibility(
        name=clip.name, duration=clip.duration, max_limit_violation=violation, max_stance_slip=slip,
        min_foot_height=float(heights.min()), max_stance_tilt=tilt,
        max_joint_speed=float(np.abs(clip.joint_vel).max()), max_joint_acc=float(np.abs(acc).max()),
        max_airborne_time=float(airborne), max_zmp_outside=zmp_out,
    )
