"""The robot backend interface of the deploy loop: read the robot's state, send joint targets.

Owns only the contract (``RobotState``, ``RobotBackend``). Implementations: the Unitree G1 over
``unitree_sdk2py`` (``deploy/unitree.py``, with a dry-run mode), and a CPU MuJoCo backend. This
module must not import the simulator or any SDK, so every deploy module can depend on it.

Every array is in policy joint order (``robot.g1.JOINT_NAMES``), radians / seconds / SI units.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass
class RobotState:
    """One reading of the robot, what the policy's proprioception is built from."""

    q: np.ndarray
    """(29,) joint positions, rad (absolute, not relative to the default pose)."""
    dq: np.ndarray
    """(29,) joint velocities, rad/s."""
    quat: np.ndarray
    """(4,) pelvis orientation, w x y z (world ← pelvis)."""
    gyro: np.ndarray
    """(3,) pelvis angular velocity in the pelvis (IMU) frame, rad/s."""
    stamp: float
    """Time of the reading, s (the backend's clock; monotonic)."""
    tau_est: np.ndarray | None = None
    """(29,) estimated joint torques, N·m, where the backend reports them."""


class RobotBackend(ABC):
    """A robot the deploy loop can drive at the control rate: one ``read_state`` and one
    ``send_targets`` per control step. Position servo gains come from the policy (``policy.json``
    ``kp``/``kd``); the backend applies them, the loop only sends targets."""

    @abstractmethod
    def read_state(self) -> RobotState:
        """The latest state (non-blocking; the newest reading the backend has)."""

    @abstractmethod
    def send_targets(self, q_target: np.ndarray) -> None:
        """Command absolute joint position targets ``q_target`` (29,), rad."""

    @abstractmethod
    def close(self) -> None:
        """Stop commanding the robot (idempotent)."""

    def __enter__(self) -> RobotBackend:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
