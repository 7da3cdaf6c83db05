"""The robot backend interface of the deploy loop: what a robot can give, read its state, send targets.

Owns only the contract (``RobotState``, ``BallState``, the capability names, ``RobotBackend``,
``check_capabilities``). A backend declares its ``capabilities``: robot state (always), base pose,
ball state, a depth camera with a ball mask, a gimbal angle, and (simulators) hit and fall events.
The deploy loop checks a policy's needs against them at start and stops with one line naming what
is missing; it never reaches into a backend's internals. Implementations: the Unitree G1 over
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


ROBOT_STATE = "robot_state"
"""``read_state``: joint angles and velocities, IMU orientation and gyro (every backend)."""
BASE_POSE = "base_pose"
"""``base_pose``: the pelvis position and heading in the world (simulation, motion capture)."""
BALL_STATE = "ball_state"
"""``ball_state``: the ball relative to the pelvis (simulation, an external ball tracker)."""
DEPTH_CAMERA = "depth_camera"
"""``camera``: a depth image with the tracker's ball mask."""
GIMBAL = "gimbal"
"""``gimbal_angle``: the camera gimbal's pitch."""
SIMULATED = "simulated"
"""A simulated robot: ``throw`` launches a ball, ``events`` reports hits and falls."""


@dataclass
class BallState:
    """The ball as the state-oracle policy sees it, and whether a thrown ball is in play."""

    pos_h: np.ndarray
    """(3,) ball position relative to the pelvis, heading frame, m."""
    vel_h: np.ndarray
    """(3,) ball velocity relative to the pelvis, heading frame, m/s."""
    live: bool
    """A thrown ball is in play."""


class RobotBackend(ABC):
    """A robot the deploy loop can drive at the control rate: one ``read_state`` and one
    ``send_targets`` per control step. Position servo gains come from the policy (``policy.json``
    ``kp``/``kd``); the backend applies them, the loop only sends targets. The optional readings
    are methods that a backend implements and lists in ``capabilities``."""

    name = "robot"
    """How messages name this backend ("the G1", "the MuJoCo robot")."""
    capabilities: frozenset[str] = frozenset({ROBOT_STATE})
    target_limits: np.ndarray | None = None
    """(29, 2) rad: targets outside are refused by the robot, so the loop clips to them (None: the
    robot takes any target; a simulator's joint limits act on the joints, as in training)."""

    def base_pose(self) -> tuple[np.ndarray, float]:
        """(xy (2,), yaw) of the pelvis in the world (``BASE_POSE``)."""
        raise NotImplementedError(f"{self.name} has no base pose")

    def ball_state(self) -> BallState:
        """The ball relative to the pelvis (``BALL_STATE``)."""
        raise NotImplementedError(f"{self.name} has no ball-state source")

    def camera(self) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, float]:
        """(H, W) depth in metres and (H, W) bool ball mask (``DEPTH_CAMERA``), taken now; or with a third
        item, the capture time on ``read_state``'s clock, s (a real camera: the perception node then
        gates its staleness). The image spans the camera field of view the policy was trained with."""
        raise NotImplementedError(f"{self.name} has no depth camera")

    def gimbal_angle(self) -> float:
        """The gimbal's pitch, rad (``GIMBAL``)."""
        raise NotImplementedError(f"{self.name} has no gimbal")

    def events(self) -> dict[str, bool]:
        """``{"hit": …, "fell": …}`` of the last step (``SIMULATED``): the ball touched the robot;
        the robot is in the fall state (``rewards.fall_state``; the loop counts each fall once)."""
        raise NotImplementedError(f"{self.name} reports no hit or fall events")

    def throw(self, throws, k: int = 0) -> None:
        """Launch throw ``k`` of ``throws`` (a ``launcher.Throws``) at the robot now (``SIMULATED``)."""
        raise NotImplementedError(f"{self.name} cannot throw balls")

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


BALL_SOURCES = ("truth", "estimator")
"""Where a state-oracle policy's ball comes from: the backend's ``ball_state`` (a simulator's truth,
an external tracker), or ``estimator``: the backend's camera through ``estimator.py``."""


def policy_needs(meta: dict, ball_source: str = "truth", barrier_filter: bool = False) -> dict[str, str]:
    """Capability → why the policy of ``policy.json`` ``meta`` needs it, its ball (and the
    +filter's, where ``barrier_filter``) read from ``ball_source``."""
    perception = meta.get("perception", "state")
    needs = {}
    reader = ("a state-oracle policy with the +filter" if perception == "state" and barrier_filter
              else "a state-oracle policy" if perception == "state" else "the +filter" if barrier_filter else None)
    if reader is not None and ball_source == "estimator":
        needs[DEPTH_CAMERA] = f"{reader} with --ball-source estimator needs a depth camera with a ball mask"
    elif reader is not None:
        needs[BALL_STATE] = f"{reader} needs a ball-state source"
    if perception in ("fixed_camera", "gimbal"):
        needs[DEPTH_CAMERA] = f"a {perception} policy needs a depth camera with a ball mask"
    if perception == "gimbal":
        needs[GIMBAL] = "a gimbal policy needs the gimbal's angle"
    return needs


HOW_TO_SERVE = {
    BALL_STATE: "use --ball-source estimator (the head camera's depth and ball mask through estimator.py), "
                "a camera policy, or give the backend an external ball tracker (ball_source)",
    DEPTH_CAMERA: "give the backend a depth camera with a ball mask (camera)",
    GIMBAL: "use a fixed-camera policy (the G1's head camera has no gimbal)",
}


def check_capabilities(meta: dict, backend: RobotBackend, ball_source: str = "truth",
                       barrier_filter: bool = False) -> None:
    """One line naming what ``backend`` lacks to serve the policy of ``meta`` (its ball and the
    +filter's read from ``ball_source``), and how to fix it."""
    if ball_source not in BALL_SOURCES:
        raise ValueError(f"ball source {ball_source!r}: expected one of {', '.join(BALL_SOURCES)}")
    for capability, why in policy_needs(meta, ball_source, barrier_filter).items():
        if capability not in backend.capabilities:
            raise ValueError(f"{why} on {backend.name}: {HOW_TO_SERVE[capability]}")
