"""The project's own reference motions: keyframed targets → whole-body inverse kinematics on the G1.

Each clip is a ``Plan``: smooth task-space trajectories (centre of mass over the feet, pelvis
height and orientation, torso orientation, hand positions in the torso frame, and one track per
foot with planted stance phases and lifted swing arcs). Keyframes are joined by quintic
segments (minimum-jerk between poses at rest; ballistic segments in a leap's flight), so every
target is C². Stepping clips key the zero-moment point instead of the CoM: ``lipm_com`` plans a
linear-inverted-pendulum CoM path whose ZMP stays on the stance sole, within the sideways reach
the G1's ankle roll range allows (``LATERAL_REACH``). ``WholeBodyIK`` turns the targets of each
frame into the floating base + 29 joint angles by damped least squares, warm-started from the
previous frame, with a fixed iteration count: no randomness, so a clip regenerates bit for bit.
Bodies and velocities then follow from forward kinematics and finite differences
(``MotionClip.from_joint_trajectory``).

This module owns the clip catalogue (``CLIPS``) and the IK. It writes nothing to disk (see
``scripts/make_motions.py``) and must not depend on torch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from pacman_rl.motions.clip import (
    CONTROL_FPS,
    MotionClip,
    quat_from_euler_xyz,
    robot_index,
    robot_model,
)
from pacman_rl.motions.plausibility import foot_capsules
from pacman_rl.robot import g1
from pacman_rl.sim.scene import default_qpos

GRAVITY = 9.81
"""m/s², for the ballistic flight of a leap."""
IK_ITERATIONS = 20
"""Damped-least-squares iterations per frame (warm-started from the previous frame)."""
IK_SETTLE_ITERATIONS = 200
"""Iterations for the very first frame, from the default pose."""
PALM_SITES = ("left_palm", "right_palm")
SWING_DELAY = 0.15
"""Fraction of a swing during which the foot only rises, before it moves horizontally."""
SWING_QUICK_DELAY = 0.1
"""Delay of a foot that must keep up with the body (a closing step, a leap): it leaves the floor
and starts moving almost at once (the sole is ≈ 3 mm up when it does)."""
SWING_SETTLE = 0.15
"""Fraction of a swing at its end during which the foot only descends."""
SWING_TILT_FREEDOM = 0.95
"""How much the flat-sole weight eases off for a foot in the air (0: soles always flat)."""
SWING_TILT_HEIGHT = 0.01
"""Sole clearance, m, from which a swing foot may tilt freely (the weight eases off linearly below)."""
LIPM_DT = 0.01
"""Sample period of the centre-of-mass path planned from a ZMP reference, s."""
LIPM_JERK_WEIGHT = 3e-4
"""Weight of the CoM jerk (m/s³) against the ZMP tracking error (m) in ``lipm_com``."""
LIPM_DOUBLE_SUPPORT_WEIGHT = 0.2
"""ZMP tracking weight while both feet are planted (1 in single support)."""
LIPM_BOUND_PASSES = 30
"""Largest number of active-set passes of ``lipm_com`` for the CoM bounds."""
LATERAL_REACH = 0.21
"""Largest sideways distance from the CoM to a sole planted flat, m: the hips are 0.117 m off
the pelvis centre and the legs can lean ≈ 12° within the ankle roll range (±15°, minus the IK's
limit margin)."""


@dataclass(frozen=True)
class TaskWeights:
    """Square-root weights of the IK residuals (larger wins a conflict)."""

    foot: float = 100.0
    """Foot position (m) and orientation (rad): stance feet are held where they were planted."""
    com: float = 100.0
    """Centre of mass, m: horizontal (balance over the support) and, where a plan holds it, height.
    As stiff as the feet, because the ZMP (``plausibility``) follows its second derivative."""
    pelvis_height: float = 10.0
    """Pelvis height, m."""
    pelvis_orientation: float = 3.0
    """Pelvis orientation, rad."""
    torso_orientation: float = 3.0
    """Torso orientation (lean), rad."""
    hand: float = 1.0
    """Palm positions in the torso frame, m."""
    posture: float = 0.1
    """Pull of every joint towards the default pose, rad (a weak regulariser)."""
    limit: float = 30.0
    """Push away from a joint limit once within ``limit_margin`` (residual limit·margin·x²/2 at depth x)."""
    limit_margin: float = 0.06
    """Distance from a joint limit where the avoidance term starts, rad."""
    damping: float = 1e-4
    """Levenberg–Marquardt damping of each step."""
    max_step: float = 0.25
    """Largest change of any coordinate in one iteration (rad or m)."""


@dataclass
class FrameTargets:
    """The task-space targets of one frame (world frame unless the name says otherwise)."""

    foot_pos_w: np.ndarray
    """(2, 3) ankle_roll_link origins, left then right."""
    foot_yaw: np.ndarray
    """(2,) foot headings, rad."""
    foot_flat: np.ndarray
    """(2,) weight in [0, 1] of keeping each sole parallel to the floor: 1 in stance, eased off in the
    air so a swing foot may roll and pitch within the ankle's range."""
    com_xy_w: np.ndarray
    """(2,) horizontal centre of mass of the robot."""
    pelvis_z: float
    """Pelvis (base) height (the height task unless ``com_z`` is given)."""
    pelvis_rpy: np.ndarray
    """(3,) pelvis roll, pitch, yaw (extrinsic xyz), rad."""
    torso_rpy: np.ndarray
    """(3,) torso_link roll, pitch, yaw (extrinsic xyz), rad."""
    hand_pos_t: np.ndarray
    """(2, 3) palm sites in the torso frame, left then right."""
    com_z: float | None = None
    """Centre-of-mass height; when given, the height task holds the CoM instead of the pelvis
    (stepping and leaping clips, so the CoM moves exactly as their pendulum/ballistic plan says)."""


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class WholeBodyIK:
    """Damped least squares on the floating base + 29 joints of the project's G1 model.

    Residual rows (stacked, weighted by ``TaskWeights``): both feet (position + orientation), the
    horizontal centre of mass, pelvis (or CoM) height, pelvis orientation, torso orientation, both palms in the
    torso frame, a weak posture pull to the default pose, and a limit-avoidance push within
    ``limit_margin`` of a joint limit. Joints are clamped to their range after every step.
    """

    def __init__(self, weights: TaskWeights = TaskWeights()):
        m = robot_model()
        ix = robot_index()
        self.m, self.d, self.ix, self.w = m, mujoco.MjData(m), ix, weights
        self.dofs = np.concatenate([np.arange(ix.root_qvel.start, ix.root_qvel.stop), ix.joint_qvel])  # (35,)
        self.ncols = len(self.dofs)
        self.joint_cols = np.arange(6, self.ncols)
        self.lo, self.hi = ix.joint_range[:, 0].copy(), ix.joint_range[:, 1].copy()
        self.feet = [int(b) for b in ix.foot_bodies]
        self.pelvis = int(ix.root_body)
        self.torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
        self.palms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) for s in PALM_SITES]
        self.posture = g1.DEFAULT_JOINT_POS.copy()
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._jacp2 = np.zeros((3, m.nv))
        self._jacr2 = np.zeros((3, m.nv))
        self._dq = np.zeros(m.nv)
        self._q1, self._q2, self._v3 = np.zeros(4), np.zeros(4), np.zeros(3)
        self._eye = np.zeros((g1.NUM_JOINTS, self.ncols))
        self._eye[np.arange(g1.NUM_JOINTS), self.joint_cols] = 1.0
        self._reg = weights.damping * np.eye(self.ncols)

    # ------------------------------------------------------------------ kinematic reads

    def forward(self, qpos: np.ndarray) -> None:
        """Kinematics (and com quantities the Jacobians need) of ``qpos``."""
        self.d.qpos[:] = qpos
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_comPos(self.m, self.d)

    def _body_jac(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        mujoco.mj_jacBody(self.m, self.d, self._jacp, self._jacr, body)
        return self._jacp[:, self.dofs], self._jacr[:, self.dofs]

    def com_xy(self) -> np.ndarray:
        return self.d.subtree_com[self.pelvis, :2].copy()

    # ------------------------------------------------------------------ solve

    def _rotation_error(self, quat_target: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """World-frame rotation vector taking ``quat`` to ``quat_target`` (shortest way)."""
        mujoco.mju_negQuat(self._q1, quat)
        mujoco.mju_mulQuat(self._q2, quat_target, self._q1)
        mujoco.mju_quat2Vel(self._v3, self._q2, 1.0)
        return self._v3.copy()

    def target_quats(self, tgt: FrameTargets) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Orientation targets (w x y z) of the feet (2, 4), the pelvis (4,) and the torso (4,)."""
        half = 0.5 * tgt.foot_yaw
        feet = np.stack([np.cos(half), np.zeros(2), np.zeros(2), np.sin(half)], axis=-1)
        return feet, quat_from_euler_xyz(tgt.pelvis_rpy), quat_from_euler_xyz(tgt.torso_rpy)

    def residuals(self, tgt: FrameTargets, quats=None) -> tuple[np.ndarray, np.ndarray]:
        """Weighted Jacobian rows (R, 35) and residuals (R,) of every task at the current state."""
        w, d = self.w, self.d
        feet_q, pelvis_q, torso_q = quats if quats is not None else self.target_quats(tgt)
        rows, errs = [], []

        for k, body in enumerate(self.feet):
            jp, jr = self._body_jac(body)
            rows.append(w.foot * jp)
            errs.append(w.foot * (tgt.foot_pos_w[k] - d.xpos[body]))
            scale = w.foot * np.array([tgt.foot_flat[k], tgt.foot_flat[k], 1.0])  # roll, pitch, yaw
            rows.append(scale[:, None] * jr)
            errs.append(scale * self._rotation_error(feet_q[k], d.xquat[body]))

        mujoco.mj_jacSubtreeCom(self.m, d, self._jacp, self.pelvis)
        self._jacp_com = self._jacp[:, self.dofs]  # (a copy: fancy indexing)
        rows.append(w.com * self._jacp_com[:2])
        errs.append(w.com * (tgt.com_xy_w - d.subtree_com[self.pelvis, :2]))

        jp, jr = self._body_jac(self.pelvis)
        if tgt.com_z is None:
            rows.append(w.pelvis_height * jp[2:3])
            errs.append(w.pelvis_height * np.array([tgt.pelvis_z - d.xpos[self.pelvis, 2]]))
        else:
            rows.append(w.com * self._jacp_com[2:3])
            errs.append(w.com * np.array([tgt.com_z - d.subtree_com[self.pelvis, 2]]))
        rows.append(w.pelvis_orientation * jr)
        errs.append(w.pelvis_orientation * self._rotation_error(pelvis_q, d.xquat[self.pelvis]))

        # palms in the torso frame: p_t = Rᵀ (p_h − p_o), dp_t = Rᵀ (J_h − J_o + [r]× J_ω) dq
        mujoco.mj_jacBody(self.m, d, self._jacp2, self._jacr2, self.torso)
        rows.append(w.torso_orientation * self._jacr2[:, self.dofs])
        errs.append(w.torso_orientation * self._rotation_error(torso_q, d.xquat[self.torso]))
        rot = d.xmat[self.torso].reshape(3, 3)
        for k, site in enumerate(self.palms):
            mujoco.mj_jacSite(self.m, d, self._jacp, self._jacr, site)
            r = d.site_xpos[site] - d.xpos[self.torso]
            jac = rot.T @ (self._jacp - self._jacp2 + _skew(r) @ self._jacr2)
            rows.append(w.hand * jac[:, self.dofs])
            errs.append(w.hand * (tgt.hand_pos_t[k] - rot.T @ r))

        q = d.qpos[self.ix.joint_qpos]
        rows.append(w.posture * self._eye)
        errs.append(w.posture * (self.posture - q))
        # limit avoidance: residual w·m·x²/2 with x the depth into the margin (in margins), so its
        # Jacobian w·x grows from 0 and Gauss–Newton does not chatter at the margin's edge
        m_ = w.limit_margin
        x_lo = np.maximum((self.lo + m_) - q, 0.0) / m_
        x_hi = np.maximum(q - (self.hi - m_), 0.0) / m_
        rows.append(w.limit * (x_hi - x_lo)[:, None] * self._eye)
        errs.append(-w.limit * m_ * 0.5 * (x_hi**2 + x_lo**2))
        return np.concatenate(rows, axis=0), np.concatenate(errs)

    def solve(self, qpos: np.ndarray, tgt: FrameTargets, iterations: int = IK_ITERATIONS) -> np.ndarray:
        """The qpos that best meets ``tgt``, from ``qpos`` after a fixed number of iterations."""
        qpos = qpos.copy()
        jq = self.ix.joint_qpos
        quats = self.target_quats(tgt)
        for _ in range(iterations):
            self.forward(qpos)
            jac, err = self.residuals(tgt, quats)
            step = np.linalg.solve(jac.T @ jac + self._reg, jac.T @ err)
            step *= min(1.0, self.w.max_step / max(float(np.abs(step).max()), 1e-12))
            self._dq[self.dofs] = step
            mujoco.mj_integratePos(self.m, qpos, self._dq, 1.0)
            qpos[jq] = np.clip(qpos[jq], self.lo, self.hi)
        self.forward(qpos)
        return qpos

    def task_errors(self, tgt: FrameTargets) -> dict[str, float]:
        """Unweighted errors of the main tasks at the current state (m or rad), for diagnostics."""
        d = self.d
        foot = max(float(np.linalg.norm(tgt.foot_pos_w[k] - d.xpos[b])) for k, b in enumerate(self.feet))
        _, _, torso_q = self.target_quats(tgt)
        return {"foot": foot, "com": float(np.linalg.norm(tgt.com_xy_w - self.com_xy())),
                "height": abs(tgt.pelvis_z - float(d.xpos[self.pelvis, 2])) if tgt.com_z is None
                else abs(tgt.com_z - float(d.subtree_com[self.pelvis, 2])),
                "torso": float(np.linalg.norm(self._rotation_error(torso_q, d.xquat[self.torso])))}


# ---------------------------------------------------------------------------- trajectories


def quintic(p0, v0, a0, p1, v1, a1, duration: float, t: float) -> np.ndarray:
    """Value at ``t`` ∈ [0, duration] of the quintic meeting position/velocity/acceleration at both ends."""
    p0, v0, a0, p1, v1, a1 = (np.asarray(x, dtype=np.float64) for x in (p0, v0, a0, p1, v1, a1))
    T = duration
    d = p1 - p0 - v0 * T - 0.5 * a0 * T * T
    dv = v1 - v0 - a0 * T
    da = a1 - a0
    c3 = (10 * d - 4 * dv * T + 0.5 * da * T * T) / T**3
    c4 = (-15 * d + 7 * dv * T - da * T * T) / T**4
    c5 = (6 * d - 3 * dv * T + 0.5 * da * T * T) / T**5
    return p0 + v0 * t + 0.5 * a0 * t * t + c3 * t**3 + c4 * t**4 + c5 * t**5


def minimum_jerk(u: float) -> float:
    """0 → 1 minimum-jerk profile at the fraction ``u`` (zero velocity and acceleration at both ends)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


def lift_profile(u: float) -> float:
    """0 → 1 → 0 swing-height bump (peak 1 at u = ½; zero velocity and acceleration at both ends)."""
    u = min(max(u, 0.0), 1.0)
    return 64.0 * (u * (1.0 - u)) ** 3


class Track:
    """A C² piecewise-quintic trajectory through knots (t, p, v, a); it holds the last value after the end."""

    def __init__(self, value):
        value = np.atleast_1d(np.asarray(value, dtype=np.float64))
        zero = np.zeros_like(value)
        self.knots: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = [(0.0, value, zero, zero)]

    @property
    def value(self) -> np.ndarray:
        return self.knots[-1][1]

    def knot(self, t: float, p, v=0.0, a=0.0) -> None:
        """Pass through ``p`` with velocity ``v`` and acceleration ``a`` at time ``t`` (after the last knot)."""
        last = self.knots[-1]
        if t < last[0] - 1e-9:
            raise ValueError(f"track knots must be in time order: {t} after {last[0]}")
        shape = last[1].shape
        p, v, a = (np.broadcast_to(np.asarray(x, dtype=np.float64), shape).copy() for x in (p, v, a))
        if t <= last[0] + 1e-9:
            self.knots[-1] = (last[0], p, v, a)
        else:
            self.knots.append((float(t), p, v, a))

    def hold_until(self, t: float) -> None:
        """Stay at the last value (at rest) until ``t``."""
        if t > self.knots[-1][0] + 1e-9:
            self.knot(t, self.value)

    def __call__(self, t: float) -> np.ndarray:
        knots = self.knots
        if t >= knots[-1][0]:
            return knots[-1][1].copy()
        i = max(k for k in range(len(knots)) if knots[k][0] <= t)
        (t0, p0, v0, a0), (t1, p1, v1, a1) = knots[i], knots[i + 1]
        return quintic(p0, v0, a0, p1, v1, a1, t1 - t0, t - t0)


@dataclass
class Swing:
    """One swing of a foot: lifted at ``t0``, set down at ``t1`` at ``xy`` / ``yaw``."""

    t0: float
    t1: float
    start_xy: np.ndarray
    end_xy: np.ndarray
    start_yaw: float
    end_yaw: float
    lift: float
    """Peak sole clearance, m."""
    delay: float
    """Fraction of the swing spent rising before the foot moves horizontally."""


class FootTrack:
    """Where one foot is: planted exactly between swings; a lift bump and a minimum-jerk path during one.

    The horizontal path may start after a ``delay`` fraction of the swing (the foot first leaves
    the floor straight up, so it does not outrun the body); it ends ``SWING_SETTLE`` before the
    touch-down, so the sole comes down vertically and does not slide in.
    """

    def __init__(self, xy: np.ndarray, z: float, yaw: float = 0.0):
        self.start_xy = np.asarray(xy, dtype=np.float64).copy()
        self.z = z
        self.start_yaw = yaw
        self.swings: list[Swing] = []

    @property
    def xy(self) -> np.ndarray:
        """Where the foot is planted after the last swing so far."""
        return self.swings[-1].end_xy if self.swings else self.start_xy

    @property
    def yaw(self) -> float:
        return self.swings[-1].end_yaw if self.swings else self.start_yaw

    def swing(self, t0: float, t1: float, delta_xy, lift: float, delay: float = SWING_DELAY,
              delta_yaw: float = 0.0) -> None:
        if self.swings and t0 < self.swings[-1].t1:
            raise ValueError("foot swings must not overlap")
        self.swings.append(Swing(t0, t1, self.xy.copy(), self.xy + np.asarray(delta_xy, dtype=np.float64),
                                 self.yaw, self.yaw + delta_yaw, lift, delay))

    def __call__(self, t: float) -> tuple[np.ndarray, float, float]:
        """(position (3,), yaw, flatness weight: 1 in stance, less in the air) at ``t``."""
        xy, yaw = self.start_xy, self.start_yaw
        for s in self.swings:
            if t >= s.t1:
                xy, yaw = s.end_xy, s.end_yaw
            elif t > s.t0:
                u = (t - s.t0) / (s.t1 - s.t0)
                k = minimum_jerk((u - s.delay) / (1.0 - s.delay - SWING_SETTLE))
                height = s.lift * lift_profile(u)
                pos = np.array([*(s.start_xy + k * (s.end_xy - s.start_xy)), self.z + height])
                flat = 1.0 - SWING_TILT_FREEDOM * min(height / SWING_TILT_HEIGHT, 1.0)
                return pos, s.start_yaw + k * (s.end_yaw - s.start_yaw), flat
            else:
                break
        return np.array([*xy, self.z]), yaw, 1.0


@dataclass(frozen=True)
class StandPose:
    """The planted reference stand the clips start from (the default pose, soles on the floor)."""

    qpos: np.ndarray
    """(nq,) full qpos of the stand."""
    foot_xy: np.ndarray
    """(2, 2) ankle_roll_link origins, left then right."""
    foot_z: float
    """Height of a flat foot's ankle_roll_link origin with its lowest capsule point on the floor, m."""
    sole_center_b: np.ndarray
    """(2,) sole centre (foot site) in the ankle_roll frame, xy, m."""
    com_xy: np.ndarray
    """(2,) horizontal centre of mass."""
    com_height: float
    """Height of the centre of mass, m (the pendulum length of ``lipm_com``)."""
    pelvis_z: float
    hand_pos_t: np.ndarray
    """(2, 3) palms in the torso frame."""

    def sole_center(self, foot_xy: np.ndarray) -> np.ndarray:
        """Sole centre (xy) of a foot planted at ``foot_xy`` with zero yaw."""
        return np.asarray(foot_xy) + self.sole_center_b


def stand_pose() -> StandPose:
    """The default pose (SPEC §1) lowered until its soles touch the floor, with the targets it meets."""
    m = robot_model()
    ix = robot_index()
    d = mujoco.MjData(m)
    qpos = default_qpos(m, ix)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(m, d)
    lowest = min(float(caps.lowest_z(d.xpos[b], d.xquat[b])) for caps, b in zip(foot_capsules(), ix.foot_bodies))
    qpos[ix.root_qpos.start + 2] -= lowest
    flat = np.array([1.0, 0.0, 0.0, 0.0])
    foot_z = -float(foot_capsules()[0].lowest_z(np.zeros(3), flat))
    ik = WholeBodyIK()
    ik.forward(qpos)
    feet = ik.d.xpos[ix.foot_bodies, :2].copy()
    feet[:, 1] = 0.5 * (feet[0, 1] - feet[1, 1]) * np.array([1.0, -1.0])  # exactly symmetric
    feet[:, 0] = feet.mean(axis=0)[0]
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "left_foot")
    rot = ik.d.xmat[ik.torso].reshape(3, 3)
    hands = np.array([rot.T @ (ik.d.site_xpos[s] - ik.d.xpos[ik.torso]) for s in ik.palms])
    hands[1] = hands[0] * np.array([1.0, -1.0, 1.0])
    pelvis_z = float(qpos[ix.root_qpos.start + 2])
    com = ik.com_xy()
    com[1] = 0.0
    com_height = float(ik.d.subtree_com[ik.pelvis, 2])
    pose = StandPose(qpos=qpos, foot_xy=feet, foot_z=foot_z, sole_center_b=m.site_pos[site, :2].copy(),
                     com_xy=com, com_height=com_height, pelvis_z=pelvis_z, hand_pos_t=hands)
    # settle the stand onto its own (symmetrised) targets
    settled = ik.solve(qpos, Plan(pose).targets(0.0), IK_SETTLE_ITERATIONS)
    return replace(pose, qpos=settled)


# ---------------------------------------------------------------------------- plans


class Plan:
    """Task-space targets as functions of time, built step by step from keyframes.

    ``move(duration, steps, **targets)`` drives the named tracks (``com_xy``, ``pelvis_z``,
    ``com_z``, ``pelvis_rpy``, ``torso_rpy``, ``hands``) from their current values to ``targets`` with a
    minimum-jerk profile while feet in ``steps`` swing; other tracks hold. ``knot`` sets a knot
    with velocity and acceleration (ballistic phases). ``overlay`` adds a function of time.
    """

    TRACKS = ("com_xy", "pelvis_z", "com_z", "pelvis_rpy", "torso_rpy", "hands")

    def __init__(self, stand: StandPose, zmp: bool = False, com_height: bool = False):
        self.stand = stand
        self.zmp = zmp
        """Treat the ``com_xy`` track as the ZMP reference and plan the CoM by ``lipm_com`` (walking);
        otherwise the CoM follows ``com_xy`` itself (standing motions, and a leap's flight)."""
        self.com_height = com_height or zmp
        """The height task follows the ``com_z`` track (the CoM) instead of ``pelvis_z``."""
        self._com_path: np.ndarray | None = None
        self.t = 0.0
        self.tracks = {"com_xy": Track(stand.com_xy), "pelvis_z": Track(stand.pelvis_z),
                       "com_z": Track(stand.com_height),
                       "pelvis_rpy": Track(np.zeros(3)), "torso_rpy": Track(np.zeros(3)),
                       "hands": Track(stand.hand_pos_t.reshape(-1))}
        self.feet = [FootTrack(xy, stand.foot_z) for xy in stand.foot_xy]
        self.overlays: dict[str, list[Callable[[float], np.ndarray]]] = {k: [] for k in self.TRACKS}

    @property
    def duration(self) -> float:
        """End of the plan (the time cursor after the last ``move``/``hold``), s."""
        return self.t

    def move(self, duration: float, steps=(), **targets) -> Plan:
        """Go to ``targets`` over ``duration`` s while the feet of ``steps`` swing.

        ``steps``: [(foot 0|1, (dx, dy), lift m[, delay]), …] (``delay``: see ``FootTrack``).
        """
        t0, t1 = self.t, self.t + duration
        for name, value in targets.items():
            track = self.tracks[name]
            track.hold_until(t0)
            track.knot(t1, np.asarray(value, dtype=np.float64).reshape(-1))
        for foot, delta, lift, *delay in steps:
            self.feet[foot].swing(t0, t1, delta, lift, *delay)
        self.t = t1
        return self

    def hold(self, duration: float) -> Plan:
        self.t += duration
        return self

    def knot(self, name: str, t: float, p, v=0.0, a=0.0) -> None:
        track = self.tracks[name]
        track.hold_until(min(t, self.t))
        track.knot(t, p, v, a)

    def overlay(self, name: str, fn: Callable[[float], np.ndarray]) -> None:
        self.overlays[name].append(fn)

    def value(self, name: str, t: float) -> np.ndarray:
        out = self.tracks[name](t)
        for fn in self.overlays[name]:
            out = out + fn(t)
        return out

    def com_xy(self, t: float) -> np.ndarray:
        """The CoM target at ``t``: the ``com_xy`` track, or the LIPM path over it as a ZMP reference."""
        if not self.zmp:
            return self.value("com_xy", t)
        if self._com_path is None:
            self.replan_com()
        x = min(max(t / LIPM_DT, 0.0), len(self._com_path) - 1.0)
        i = min(int(x), len(self._com_path) - 2)
        u = x - i
        return (1.0 - u) * self._com_path[i] + u * self._com_path[i + 1]

    def replan_com(self) -> None:
        """Plan the CoM path of a ZMP plan (``lipm_com``) at ``LIPM_DT``.

        The ZMP reference binds fully in single support and only weakly in double support, where
        any point between the feet will do (``LIPM_DOUBLE_SUPPORT_WEIGHT``); the CoM stays within
        ``LATERAL_REACH`` of every sole planted flat (the ankle roll range bounds how far the legs
        can lean sideways).
        """
        n = int(round(self.duration / LIPM_DT)) + 1
        times = np.arange(n) * LIPM_DT
        zmp = np.stack([self.value("com_xy", t) for t in times])
        lower = np.full((n, 2), -np.inf)
        upper = np.full((n, 2), np.inf)
        double = np.zeros(n, dtype=bool)
        for i, t in enumerate(times):
            planted = [self.stand.sole_center(pos[:2]) for pos, _, flat in (f(t) for f in self.feet) if flat == 1.0]
            double[i] = len(planted) == 2
            for sole in planted:
                lower[i, 1] = max(lower[i, 1], sole[1] - LATERAL_REACH)
                upper[i, 1] = min(upper[i, 1], sole[1] + LATERAL_REACH)
        weight = np.where(double, LIPM_DOUBLE_SUPPORT_WEIGHT, 1.0)
        height = np.array([self.value("com_z", t)[0] for t in times]) if self.com_height else self.stand.com_height
        self._com_path = lipm_com(zmp, LIPM_DT, height, weight, lower, upper)

    def targets(self, t: float) -> FrameTargets:
        feet = [f(t) for f in self.feet]
        return FrameTargets(
            foot_pos_w=np.stack([p for p, _, _ in feet]), foot_yaw=np.array([y for _, y, _ in feet]),
            foot_flat=np.array([f for _, _, f in feet]), com_xy_w=self.com_xy(t),
            pelvis_z=float(self.value("pelvis_z", t)[0]),
            com_z=float(self.value("com_z", t)[0]) if self.com_height else None,
            pelvis_rpy=self.value("pelvis_rpy", t), torso_rpy=self.value("torso_rpy", t),
            hand_pos_t=self.value("hands", t).reshape(2, 3))

    # ------------------------------------------------------------------ helpers for the clip builders

    def sole(self, foot: int) -> np.ndarray:
        """Sole centre (xy) of ``foot`` where it is planted now."""
        return self.stand.sole_center(self.feet[foot].xy)

    def over(self, foot: int, toward_center: float = 0.01) -> np.ndarray:
        """A point over ``foot``'s sole, ``toward_center`` m towards the other foot (single-support ZMP/CoM)."""
        own, other = self.sole(foot), self.sole(1 - foot)
        direction = (other - own) / max(float(np.linalg.norm(other - own)), 1e-9)
        return own + toward_center * direction

    def middle(self) -> np.ndarray:
        """A CoM target midway between the soles (double support)."""
        return 0.5 * (self.sole(0) + self.sole(1)) + (self.stand.com_xy - self.stand.sole_center(
            self.stand.foot_xy.mean(axis=0)))

    def hands(self, left=(0.0, 0.0, 0.0), right=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Palm targets offset from the stand's, in the torso frame."""
        return (self.stand.hand_pos_t + np.array([left, right], dtype=np.float64)).reshape(-1)


def lipm_com(zmp: np.ndarray, dt: float, com_height: float | np.ndarray, zmp_weight: np.ndarray | None = None,
             lower: np.ndarray | None = None, upper: np.ndarray | None = None,
             jerk_weight: float = LIPM_JERK_WEIGHT) -> np.ndarray:
    """Centre-of-mass path (n, D) whose linear-inverted-pendulum ZMP follows ``zmp`` (n, D), at rest at both ends.

    Least squares over the whole path (a boundary-value problem, so the CoM anticipates, as in
    preview control): ``zmp_weight``·(c − h/(g + ḧ) c̈ − zmp) at every sample (``com_height`` h:
    a constant or (n,) samples), ``jerk_weight``·c⃛ for smoothness, and c = zmp, ċ = 0 at the
    first and last sample; ``lower`` ≤ c ≤ ``upper`` (n, D; ±inf where free) by a primal
    active-set method (at most ``LIPM_BOUND_PASSES`` passes).
    """
    n, dims = zmp.shape
    weight = np.ones(n) if zmp_weight is None else np.asarray(zmp_weight, dtype=np.float64)
    h = np.broadcast_to(np.asarray(com_height, dtype=np.float64), (n,))
    h_acc = np.zeros(n)
    h_acc[1:-1] = (h[2:] - 2.0 * h[1:-1] + h[:-2]) / dt**2
    idx = np.arange(1, n - 1)
    k = (h / (GRAVITY + h_acc) / dt**2)[idx]
    track = np.zeros((n - 2, n))
    track[idx - 1, idx - 1] = -k
    track[idx - 1, idx] = 1.0 + 2.0 * k
    track[idx - 1, idx + 1] = -k
    track *= weight[idx, None]
    jerk = np.zeros((n - 3, n))
    j = np.arange(n - 3)
    for off, c in enumerate((-1.0, 3.0, -3.0, 1.0)):
        jerk[j, j + off] = c * jerk_weight / dt**3
    ends = np.zeros((4, n))
    ends[[0, 1, 2, 3], [0, 1, n - 2, n - 1]] = 1e3
    a = np.concatenate([track, jerk, ends])
    normal = a.T @ a
    lower = np.full((n, dims), -np.inf) if lower is None else lower
    upper = np.full((n, dims), np.inf) if upper is None else upper
    out = np.empty((n, dims))
    for d in range(dims):  # the axes are independent
        b = np.concatenate([weight[idx] * zmp[1:-1, d], np.zeros(n - 3), 1e3 * zmp[[0, 0, -1, -1], d]])
        rhs = a.T @ b
        lo, hi = lower[:, d], upper[:, d]
        at_lo = np.zeros(n, dtype=bool)
        at_hi = np.zeros(n, dtype=bool)
        for _ in range(LIPM_BOUND_PASSES):  # primal active set on the box constraints
            fixed = at_lo | at_hi
            c = np.where(at_lo, lo, np.where(at_hi, hi, 0.0))
            free = ~fixed
            c[free] = np.linalg.solve(normal[np.ix_(free, free)], rhs[free] - normal[np.ix_(free, fixed)] @ c[fixed])
            grad = normal @ c - rhs  # of ½cᵀNc − rhsᵀc: a bound holds only while it pushes the right way
            release = (at_lo & (grad < 0)) | (at_hi & (grad > 0))
            over_lo, over_hi = free & (c < lo - 1e-9), free & (c > hi + 1e-9)
            if not (release.any() or over_lo.any() or over_hi.any()):
                break
            at_lo = (at_lo & ~release) | over_lo
            at_hi = (at_hi & ~release) | over_hi
        out[:, d] = c
    return out


def _envelope(t: float, duration: float, ramp: float) -> float:
    """0 → 1 → 0 smooth window: ramps of ``ramp`` s at both ends of [0, duration]."""
    return minimum_jerk(t / ramp) * minimum_jerk((duration - t) / ramp)


def _mirror(side: int, xyz) -> np.ndarray:
    """A hand offset for the leading side: (left, right) for side +1, mirrored for −1."""
    x, y, z = xyz
    return np.array([x, side * y, z])


# ------------------------------------------------------------------ the clip builders (side: +1 left, −1 right)


def _stand_sway(p: Plan, side: int) -> None:
    duration, ramp = 14.0, 2.0
    two_pi = 2.0 * math.pi
    env = lambda t: _envelope(t, duration, ramp)  # noqa: E731
    p.overlay("com_xy", lambda t: env(t) * np.array([0.012 * math.sin(two_pi * 0.21 * t),
                                                     0.035 * math.sin(two_pi * 0.29 * t + 0.5)]))
    p.overlay("pelvis_z", lambda t: env(t) * np.array([-0.006 * (1.0 - math.cos(two_pi * 0.13 * t))]))
    p.overlay("pelvis_rpy", lambda t: env(t) * np.array([0.02 * math.sin(two_pi * 0.29 * t + 2.0), 0.0,
                                                         0.05 * math.sin(two_pi * 0.11 * t)]))
    p.overlay("torso_rpy", lambda t: env(t) * np.array([0.04 * math.sin(two_pi * 0.29 * t + 0.9),
                                                        0.03 * math.sin(two_pi * 0.17 * t),
                                                        0.08 * math.sin(two_pi * 0.11 * t + 0.4)]))
    p.overlay("hands", lambda t: env(t) * np.array([0.03, 0.0, 0.01, -0.03, 0.0, 0.01])
              * math.sin(two_pi * 0.29 * t + 0.5))
    p.hold(duration)


def _crouch(p: Plan, side: int) -> None:
    s = p.stand
    p.hold(0.6)
    for depth in (0.10, 0.18, 0.14, 0.18):
        k = depth / 0.18
        p.move(0.9, pelvis_z=s.pelvis_z - depth, pelvis_rpy=(0.0, 0.30 * k, 0.0), torso_rpy=(0.0, 0.40 * k, 0.0),
               hands=p.hands((0.14 * k, 0.0, 0.10 * k), (0.14 * k, 0.0, 0.10 * k)))
        p.hold(0.5)
        p.move(0.9, pelvis_z=s.pelvis_z, pelvis_rpy=(0, 0, 0), torso_rpy=(0, 0, 0), hands=p.hands())
        p.hold(0.6)


def _duck(p: Plan, side: int) -> None:
    s = p.stand
    p.hold(0.5)
    for depth in (0.12, 0.16, 0.10, 0.17, 0.14):
        k = depth / 0.17
        guard = (0.20 * k, -0.04 * k, 0.26 * k)  # palms up in front of the face
        p.move(0.35, pelvis_z=s.pelvis_z - depth, pelvis_rpy=(0.0, 0.30 * k, 0.0), torso_rpy=(0.0, 0.70 * k, 0.0),
               hands=p.hands(guard, _mirror(-1, guard)))
        p.hold(0.25)
        p.move(0.5, pelvis_z=s.pelvis_z, pelvis_rpy=(0, 0, 0), torso_rpy=(0, 0, 0), hands=p.hands())
        p.hold(0.8)


def _lean(p: Plan, side: int) -> None:
    s = p.stand
    p.hold(0.5)
    for amplitude, speed in ((0.30, 0.5), (0.45, 0.5), (0.38, 0.35), (0.45, 0.4), (0.25, 0.3)):
        out = _mirror(side, (0.0, 0.06, -0.02))  # leaning-side arm drops a little and opens
        counter = _mirror(side, (0.02, -0.10, 0.08))  # the other arm rises out for balance
        left, right = (out, counter) if side > 0 else (counter, out)
        p.move(speed, torso_rpy=(-side * amplitude, 0.05, 0.0), pelvis_rpy=(-side * 0.25 * amplitude, 0.0, 0.0),
               pelvis_z=s.pelvis_z - 0.03 * amplitude / 0.45, hands=p.hands(left, right))
        p.hold(0.4)
        p.move(speed + 0.2, torso_rpy=(0, 0, 0), pelvis_rpy=(0, 0, 0), pelvis_z=s.pelvis_z, hands=p.hands())
        p.hold(0.5)


def _sidestep(p: Plan, side: int) -> None:
    """ZMP plan (``Plan.zmp``): centre → trail sole, lead foot swings out, → lead sole, trail foot closes, → centre."""
    lead, trail = (0, 1) if side > 0 else (1, 0)
    p.hold(0.5)
    for size in (0.12, 0.14, 0.10, 0.13, 0.14, 0.11):  # the ankle roll range (±15°) bounds the step
        p.move(0.25, com_xy=p.over(trail, -0.02))  # ZMP to the outer half of the trail sole
        p.move(0.35, steps=[(lead, (0.0, side * size), 0.06)])  # the body falls towards the lead side
        p.move(0.06, com_xy=p.over(lead, -0.02))  # quick transfer: the lead sole takes the load
        p.move(0.40, steps=[(trail, (0.0, side * size), 0.05, SWING_QUICK_DELAY)])  # the closing foot follows
        p.move(0.30, com_xy=p.middle())
        p.hold(0.5)


def _leap(p: Plan, side: int) -> None:
    """Two-footed lateral hops: crouch, push off, a ballistic flight, land and absorb, stand up."""
    s = p.stand
    flight, push, land = 0.22, 0.20, 0.20
    vz = 0.5 * GRAVITY * flight  # take-off vertical speed for the flight time
    takeoff_z = s.com_height - 0.03  # CoM height at take-off: knees still bent (flat feet cannot toe off)
    crouch_z = takeoff_z - 0.5 * vz * push  # push from rest to vz with a symmetric speed profile
    p.hold(0.6)
    for distance in (0.25, 0.30, 0.20, 0.28):
        vy = distance / (0.5 * push + flight + 0.5 * land)  # lateral CoM speed at take-off and touch-down
        c0 = p.middle()
        p.move(0.5, com_z=crouch_z, pelvis_rpy=(0.0, 0.15, 0.0), torso_rpy=(0.0, 0.20, 0.0),
               hands=p.hands((-0.06, 0.0, -0.03), (-0.06, 0.0, -0.03)))
        t_off = p.t + push
        t_down = t_off + flight
        t_rest = t_down + land
        y_off = c0[1] + side * 0.5 * vy * push
        y_down = y_off + side * vy * flight
        p.knot("com_z", t_off, takeoff_z, vz, -GRAVITY)  # the flight is ballistic
        p.knot("com_z", t_down, takeoff_z, -vz, -GRAVITY)
        p.knot("com_z", t_rest + 0.1, crouch_z)
        p.knot("com_xy", t_off, (c0[0], y_off), (0.0, side * vy), 0.0)
        p.knot("com_xy", t_down, (c0[0], y_down), (0.0, side * vy), 0.0)
        p.knot("com_xy", t_rest, (c0[0], c0[1] + side * distance))
        p.knot("torso_rpy", t_off, (-side * 0.06, 0.10, 0.0))
        p.knot("torso_rpy", t_rest, (0.0, 0.20, 0.0))
        p.knot("hands", t_off, p.hands((0.10, 0.0, 0.10), (0.10, 0.0, 0.10)))
        p.knot("hands", t_rest, p.hands((0.04, 0.0, 0.02), (0.04, 0.0, 0.02)))
        for foot in (0, 1):
            p.feet[foot].swing(t_off, t_down, (0.0, side * distance), 0.06, SWING_QUICK_DELAY)
        p.t = t_rest + 0.1
        p.move(0.7, com_z=s.com_height, pelvis_rpy=(0, 0, 0), torso_rpy=(0, 0, 0), hands=p.hands())
        p.hold(0.8)


def _step_back(p: Plan, side: int) -> None:
    """ZMP plan: → trail sole, lead foot steps back, → between the feet, → lead sole, trail foot follows."""
    s = p.stand
    p.hold(0.4)
    for i, size in enumerate((0.15, 0.20, 0.18, 0.22)):  # leg length bounds the stride at this height
        lead = 1 if i % 2 == 0 else 0  # right foot first, then alternate
        trail = 1 - lead
        p.move(0.30, com_xy=p.over(trail), com_z=s.com_height - 0.04)
        p.move(0.45, steps=[(lead, (-size, 0.0), 0.05)], torso_rpy=(0.0, -0.08, 0.0))
        p.move(0.30, com_xy=p.middle(), torso_rpy=(0, 0, 0))
        p.hold(0.3)
        p.move(0.30, com_xy=p.over(lead))
        p.move(0.45, steps=[(trail, (-size, 0.0), 0.05)])
        p.move(0.30, com_xy=p.middle(), com_z=s.com_height)
        p.hold(0.5)


@dataclass(frozen=True)
class ClipSpec:
    """One clip of the reference set: its file name, what it shows, and how its plan is built."""

    name: str
    description: str
    build: Callable[[Plan, int], None] = field(repr=False)
    side: int = 1
    """+1: the motion goes to the left; −1: its mirror image."""
    zmp: bool = False
    """Plan the CoM from a ZMP reference (stepping clips); see ``Plan.zmp``."""
    com_height: bool = False
    """The height task holds the CoM (``Plan.com_height``; implied by ``zmp``)."""


CLIPS: tuple[ClipSpec, ...] = (
    ClipSpec("stand_sway", "quiet standing: slow CoM sway (±3.5 cm), small torso/pelvis roll-pitch-yaw, "
             "arm swing; feet planted", _stand_sway),
    ClipSpec("crouch", "four slow squats (pelvis −10 to −18 cm), hips hinged, arms forward, back up", _crouch),
    ClipSpec("duck", "five quick ducks (pelvis −10 to −17 cm in 0.35 s), torso pitched forward up to 40°, "
             "hands up to guard the head", _duck),
    ClipSpec("lean_left", "five sideways leans of the torso to the left (14–26°), hips out to the right", _lean, 1),
    ClipSpec("lean_right", "mirror of lean_left", _lean, -1),
    ClipSpec("sidestep_left", "six sidesteps to the left (10–14 cm each): lead foot out, trail foot closes; "
             "CoM from a ZMP plan", _sidestep, 1, zmp=True),
    ClipSpec("sidestep_right", "mirror of sidestep_left", _sidestep, -1, zmp=True),
    ClipSpec("leap_left", "four two-footed lateral hops to the left (20–30 cm, 0.22 s ballistic flight), "
             "crouch before and after", _leap, 1, com_height=True),
    ClipSpec("leap_right", "mirror of leap_left", _leap, -1, com_height=True),
    ClipSpec("step_back", "four steps backwards (15–22 cm), leading foot alternating, slight lean back; "
             "CoM from a ZMP plan", _step_back, zmp=True),
)
"""The reference set, in the order the script writes it (each ``motions/<name>.npz``)."""


def clip_spec(name: str) -> ClipSpec:
    for spec in CLIPS:
        if spec.name == name:
            return spec
    raise KeyError(f"no clip {name!r} (clips: {', '.join(s.name for s in CLIPS)})")


def build_plan(spec: ClipSpec, stand: StandPose | None = None) -> Plan:
    plan = Plan(stand or stand_pose(), zmp=spec.zmp, com_height=spec.com_height)
    spec.build(plan, spec.side)
    return plan


def generate_clip(spec: ClipSpec | str, fps: float = CONTROL_FPS, stand: StandPose | None = None,
                  diagnostics: dict | None = None) -> MotionClip:
    """The clip of ``spec`` at ``fps``: per-frame IK on its plan, then FK and finite-difference velocities.

    ``diagnostics``, when given, receives the largest IK task errors over the clip (m / rad).
    """
    spec = clip_spec(spec) if isinstance(spec, str) else spec
    stand = stand or stand_pose()
    plan = build_plan(spec, stand)
    n = int(round(plan.duration * fps)) + 1
    ik = WholeBodyIK()
    ix = ik.ix
    qpos = stand.qpos.copy()
    root = np.empty((n, 7))
    joints = np.empty((n, g1.NUM_JOINTS))
    worst: dict[str, float] = {}
    for i in range(n):
        tgt = plan.targets(i / fps)
        qpos = ik.solve(qpos, tgt, IK_SETTLE_ITERATIONS if i == 0 else IK_ITERATIONS)
        root[i] = qpos[ix.root_qpos]
        joints[i] = qpos[ix.joint_qpos]
        for key, err in ik.task_errors(tgt).items():
            worst[key] = max(worst.get(key, 0.0), err)
    if diagnostics is not None:
        diagnostics.update(worst)
    return MotionClip.from_joint_trajectory(fps, root[:, :3], root[:, 3:], joints, name=spec.name)
