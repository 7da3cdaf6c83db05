"""The Unitree G1 (29 DoF) facts: joint order, actuator table, default pose, action scale.

This module is the one place these numbers live (SPEC §1). It holds plain Python/NumPy data and
must not import the simulator: the scene builder, the environment, the exporter and the deploy
loop all read from here.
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

    @property
    def kp(self) -> float:
        return self.armature * NATURAL_FREQ**2

    @property
    def kd(self) -> float:
        return 2.0 * DAMPING_RATIO * self.armature * NATURAL_FREQ


MOTOR_GROUPS: tuple[MotorGroup, ...] = (
    MotorGroup("7520-22", ("hip_pitch", "hip_roll", "knee"), 0.025101925, 139.0),
    MotorGroup("7520-14", ("hip_yaw", "waist_yaw"), 0.010177520, 88.0),
    MotorGroup("5020x2", ("ankle_pitch", "ankle_roll", "waist_roll", "waist_pitch"), 0.007219450, 50.0),
    MotorGroup("5020", ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll"),
               0.003609725, 25.0),
    MotorGroup("5010", ("wrist_pitch", "wrist_yaw"), 8.6110 / NATURAL_FREQ**2, 10.0),
)


def _suffix(joint: str) -> str:
    name = joint.removesuffix("_joint")
    for side in ("left_", "right_"):
        name = name.removeprefix(side)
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
