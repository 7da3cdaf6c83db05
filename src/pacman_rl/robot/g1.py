"""The Unitree G1 (29 DoF) facts: joint order, actuator table, motor model, default pose, action scale.

This module is the one place these numbers live (SPEC §1). It holds plain Python/NumPy data and
must not import the simulator: the scene builder, the environment, the exporter and the deploy
loop all read from here. ``motor_command`` is the one reference definition of the release's
actuator model (torque–speed limit and joint friction); the batched simulator's warp kernel
computes the same formula and the CPU MuJoCo backend calls it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pacman_rl import PROJECT_ROOT

G1_XML = PROJECT_ROOT / "assets" / "g1" / "g1.xml"
"""The upstream G1 MJCF (collision capsules in group 3, mesh visuals in group 2)."""

_LEG = ("hip_pitch", "hip_roll", "hip_yaw", "knee", "ankle_pitch", "ankle_roll")
_ARM = ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll", "wrist_pitch",
        "wrist_yaw")

JOINT_NAMES: tuple[str, ...] = (
    *(f"left_{j}_joint" for j in _LEG),
    *(f"right_{j}_joint" for j in _LEG),
    "waist_yaw_joint", "waist_roll_joint", "waist_pitch_joint",
    *(f"left_{j}_joint" for j in _ARM),
    *(f"right_{j}_joint" for j in _ARM),
)
"""Policy joint order = MJCF depth-first order (29 names)."""
NUM_JOINTS = len(JOINT_NAMES)

CAMERA_MOUNT_POS = (0.08, 0.0, 0.45)
"""Head camera position in the torso frame, m (SPEC §2)."""
ROOT_BODY = "pelvis"
TORSO_BODY = "torso_link"
IMU_SITE = "imu_in_pelvis"
FOOT_BODIES = ("left_ankle_roll_link", "right_ankle_roll_link")

NATURAL_FREQ = 2.0 * math.pi * 10.0
"""Servo natural frequency, rad/s (10 Hz)."""
DAMPING_RATIO = 2.0


@dataclass(frozen=True)
class MotorGroup:
    """One row of the actuator table: the motor, its joints (suffixes) and its numbers."""

    name: str
    joints: tuple[str, ...]
    armature: float
    """Reflected rotor inertia, kg·m²."""
    effort: float
    """Torque limit, N·m."""
    torque_with: float
    """Peak torque with the direction of motion (motoring, τ·q̇ > 0), N·m (release motor model)."""
    torque_against: float
    """Peak torque against the direction of motion (braking, or q̇ = 0), N·m (release motor model)."""
    friction_static: float
    """Coulomb joint friction Fs, N·m: the model applies −Fs·tanh(q̇ / FRICTION_VELOCITY)."""
    friction_viscous: float
    """Viscous joint friction Fd, N·m·s/rad: the model applies −Fd·q̇."""

    @property
    def kp(self) -> float:
        return self.armature * NATURAL_FREQ**2

    @property
    def kd(self) -> float:
        return 2.0 * DAMPING_RATIO * self.armature * NATURAL_FREQ


MOTOR_GROUPS: tuple[MotorGroup, ...] = (
    MotorGroup("7520-22", ("hip_pitch", "hip_roll", "knee"), armature=0.025101925, effort=139.0,
               torque_with=111.0, torque_against=131.0, friction_static=2.4, friction_viscous=0.24),
    MotorGroup("7520-14", ("hip_yaw", "waist_yaw"), armature=0.010177520, effort=88.0,
               torque_with=71.0, torque_against=83.0, friction_static=1.6, friction_viscous=0.16),
    MotorGroup("5020x2", ("ankle_pitch", "ankle_roll", "waist_roll", "waist_pitch"), armature=0.007219450,
               effort=50.0, torque_with=24.8, torque_against=31.9, friction_static=0.6, friction_viscous=0.06),
    MotorGroup("5020", ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll"),
               armature=0.003609725, effort=25.0,
               torque_with=24.8, torque_against=25.0, friction_static=0.6, friction_viscous=0.06),
    # the arm curve (24.8 / 25) lies above this motor's effort limit of 10 N·m, which stays binding
    MotorGroup("5010", ("wrist_pitch", "wrist_yaw"), armature=8.6110 / NATURAL_FREQ**2, effort=10.0,
               torque_with=24.8, torque_against=25.0, friction_static=0.6, friction_viscous=0.06),
)


def _suffix(joint: str) -> str:
    name = joint.removesuffix("_joint")
    for side in ("left_", "right_"):
        name = name.removeprefix(side)
    return name


def mirror_name(name: str) -> str:
    """The joint or body mirrored across the sagittal (x-z) plane: ``left_*`` <-> ``right_*``; names
    on the plane (pelvis, waist, torso, the gimbal) are their own mirror."""
    for side, other in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(side):
            return other + name.removeprefix(side)
    return name


def motor_group(joint: str) -> MotorGroup:
    """The motor group that drives ``joint`` (a name of ``JOINT_NAMES``)."""
    suffix = _suffix(joint)
    for group in MOTOR_GROUPS:
        if suffix in group.joints:
            return group
    raise KeyError(f"no motor group for joint {joint!r}")


ARMATURE = np.array([motor_group(j).armature for j in JOINT_NAMES])
KP = np.array([motor_group(j).kp for j in JOINT_NAMES])
KD = np.array([motor_group(j).kd for j in JOINT_NAMES])
EFFORT_LIMIT = np.array([motor_group(j).effort for j in JOINT_NAMES])
ACTION_SCALE = 0.25 * EFFORT_LIMIT / KP
"""q_target = q_default + ACTION_SCALE * action (rad per unit action)."""

TORQUE_WITH = np.minimum([motor_group(j).torque_with for j in JOINT_NAMES], EFFORT_LIMIT)
"""(29,) motor model: torque limit while motoring (τ·q̇ > 0), min(curve, effort), N·m."""
TORQUE_AGAINST = np.minimum([motor_group(j).torque_against for j in JOINT_NAMES], EFFORT_LIMIT)
"""(29,) motor model: torque limit while braking or at rest (τ·q̇ ≤ 0), min(curve, effort), N·m."""
FRICTION_STATIC = np.array([motor_group(j).friction_static for j in JOINT_NAMES])
"""(29,) motor model: Coulomb friction Fs, N·m."""
FRICTION_VISCOUS = np.array([motor_group(j).friction_viscous for j in JOINT_NAMES])
"""(29,) motor model: viscous friction Fd, N·m·s/rad (also the scene's compiled joint damping)."""
FRICTION_VELOCITY = 0.01
"""Motor model: velocity scale of the smooth Coulomb friction Fs·tanh(q̇ / FRICTION_VELOCITY), rad/s."""


def friction_damping(qd: np.ndarray) -> np.ndarray:
    """(..., 29) the joint damping D, N·m·s/rad, for which ``D · q̇`` is the motor model's joint
    friction ``FRICTION_STATIC · tanh(q̇ / FRICTION_VELOCITY) + FRICTION_VISCOUS · q̇`` at ``qd``
    (..., 29); at q̇ = 0 its limit ``FRICTION_STATIC / FRICTION_VELOCITY + FRICTION_VISCOUS``."""
    x = np.asarray(qd) / FRICTION_VELOCITY
    small = np.abs(x) < 1e-4
    tanh_over_x = np.where(small, 1.0, np.tanh(x) / np.where(small, 1.0, x))
    return FRICTION_VISCOUS + FRICTION_STATIC / FRICTION_VELOCITY * tanh_over_x


def motor_command(q_target: np.ndarray, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The release's actuator model for one physics substep: (servo ctrl, joint damping).

    Inputs are (..., 29) in policy order: position targets, joint angles and joint velocities at
    the start of the substep. The PD torque ``τ_pd = KP (q_target − q) − KD q̇`` is clipped to the
    torque–speed limit, ``TORQUE_WITH`` where ``τ_pd · q̇ > 0`` (motoring) and ``TORQUE_AGAINST``
    otherwise (braking, or q̇ = 0).

    Returns (..., 29) ``ctrl`` and (..., 29) ``damping``:

    - ``ctrl = q + (τ + KD q̇) / KP``, the position target for which MuJoCo's position servo,
      ``KP (ctrl − q) − KD q̇`` on the same state, produces exactly the clipped τ. The torque thus
      still comes out of the servo, so MuJoCo keeps its implicit treatment of the servo damping
      (implicitfast); unclipped, ``ctrl == q_target``.
    - ``damping = friction_damping(q̇)``, to write as the joints' damping (``dof_damping``) for
      this substep: MuJoCo's damper force ``−damping · q̇`` is then exactly the friction
      ``−(Fs·tanh(q̇/0.01) + Fd·q̇)`` at this state, and implicitfast integrates it implicitly.

    Why damping and not an applied force (``qfrc_applied = −Fs·tanh(q̇/0.01)``): the Coulomb part's
    slope at rest, Fs/0.01 (240 N·m·s/rad at the knee, 60 at a wrist), is far above what an
    explicit 5 ms step can hold (~2·I/dt for the joint's inertia I: a few N·m·s/rad at a wrist).
    Applied explicitly it made every joint of a pinned robot at rest flip the sign of q̇ at every
    substep (up to 0.35 rad/s), and two runs 1e-7 rad apart diverged by 1e-2 rad within 0.5 s. As
    a damping, the friction cannot reverse a joint's motion within a substep. The
    speed-independent Fd is also the compiled joint damping (``scene.build_spec``), the value
    wherever the model is not applied.
    """
    q_target, q, qd = np.asarray(q_target), np.asarray(q), np.asarray(qd)
    tau_pd = KP * (q_target - q) - KD * qd
    limit = np.where(tau_pd * qd > 0, TORQUE_WITH, TORQUE_AGAINST)
    tau = np.clip(tau_pd, -limit, limit)
    ctrl = q + (tau + KD * qd) / KP
    return ctrl, friction_damping(qd)


DEFAULT_BASE_HEIGHT = 0.76
"""Pelvis height of the "knees bent" default pose, m."""
_DEFAULT_BY_NAME = {
    "left_hip_pitch_joint": -0.312, "right_hip_pitch_joint": -0.312,
    "left_knee_joint": 0.669, "right_knee_joint": 0.669,
    "left_ankle_pitch_joint": -0.363, "right_ankle_pitch_joint": -0.363,
    "left_shoulder_pitch_joint": 0.2, "right_shoulder_pitch_joint": 0.2,
    "left_shoulder_roll_joint": 0.2, "right_shoulder_roll_joint": -0.2,
    "left_elbow_joint": 0.6, "right_elbow_joint": 0.6,
}
DEFAULT_JOINT_POS = np.array([_DEFAULT_BY_NAME.get(j, 0.0) for j in JOINT_NAMES])

AMP_KEY_BODIES: tuple[str, ...] = (
    "pelvis",
    "left_hip_roll_link", "left_knee_link", "left_ankle_roll_link",
    "right_hip_roll_link", "right_knee_link", "right_ankle_roll_link",
    "left_shoulder_roll_link", "left_elbow_link", "left_wrist_yaw_link",
    "right_shoulder_roll_link", "right_elbow_link", "right_wrist_yaw_link",
)
"""The 13 key bodies of the AMP discriminator features (SPEC §5)."""


def action_reach(joint_range: np.ndarray) -> np.ndarray:
    """(29,) per joint, the action that reaches the farther joint limit from the default pose,
    ``max(|lo − q0|, |hi − q0|) / action_scale`` for a (29, 2) joint range in policy order: a
    bounded policy's actions span ± this (FastSAC's G1 bounds)."""
    lo, hi = np.asarray(joint_range, dtype=np.float64).T
    return np.maximum(np.abs(lo - DEFAULT_JOINT_POS), np.abs(hi - DEFAULT_JOINT_POS)) / ACTION_SCALE
