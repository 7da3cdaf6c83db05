"""The 50 Hz deploy loop: exported policy (+ optional walk policy) driving a ``RobotBackend``.

Owns the fixed-rate loop and its timing statistics, the observation of each policy (through
``ObservationBuilder``, from ``policy.json`` alone), the perception node between camera and policy,
the dodge ↔ walk switch with its 0.5 s joint-target blend and the automatic switch rules (walk
home after a throw has passed, dodge when home and still), and the clean shutdown that ramps the
targets to the default pose. It does not know how a backend talks to its robot.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from pacman_rl.deploy.backend import RobotBackend, RobotState
from pacman_rl.deploy.export import load_policy
from pacman_rl.deploy.observation import ObservationBuilder
from pacman_rl.deploy.perception_node import PerceptionNode
from pacman_rl.rotations import projected_gravity, yaw_of

BLEND_S = 0.5
"""Walk ↔ dodge target blend, s."""
SHUTDOWN_S = 1.0
"""Ramp to the default pose at shutdown, s."""
HOME_POS, HOME_YAW, STILL_SPEED = 0.15, 0.2, 0.2
"""Home: within this distance (m) and heading error (rad) of the station, base slower than this (m/s)."""
PASSED_S = 0.5
"""A throw has passed this long after the ball left play: walk home."""


def projected_gravity_np(quat: np.ndarray) -> np.ndarray:
    """Gravity direction in the pelvis frame for one (4,) w x y z quaternion (the training formula)."""
    return projected_gravity(torch.as_tensor(quat, dtype=torch.float64)).numpy()


def yaw_np(quat: np.ndarray) -> float:
    """Heading of one (4,) w x y z quaternion, rad (the training formula)."""
    return float(yaw_of(torch.as_tensor(quat, dtype=torch.float64)))


@dataclass
class LoopStats:
    """Per-step wall latency (policy + perception + backend step) and overruns of the period."""

    latencies: list[float] = field(default_factory=list)
    overruns: int = 0
    targets: list[np.ndarray] = field(default_factory=list)
    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    blend: list[float] = field(default_factory=list)

    def summary(self) -> str:
        lat = 1e3 * np.array(self.latencies or [0.0])
        return (f"{len(self.latencies)} steps, latency mean {lat.mean():.2f} ms, worst {lat.max():.2f} ms, "
                f"overruns {self.overruns}")


class _Policy:
    def __init__(self, path):
        self.module, self.meta = load_policy(path)
        self.builder = ObservationBuilder(self.meta)
        self.default = np.asarray(self.meta["default_joint_pos"])
        self.scale = np.asarray(self.meta["action_scale"])
        for _ in range(3):  # TorchScript profiles its first calls: keep that out of the control loop
            self.act(np.zeros(int(self.meta["obs_dim"])))

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.module(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].numpy().astype(np.float64)


class DeployLoop:
    """Drive ``backend`` with the dodge policy at ``policy`` (and a walk policy between throws)."""

    def __init__(self, policy, backend: RobotBackend, walk_policy=None, realtime: bool = True, recorder=None):
        self.dodge = _Policy(policy)
        self.walk = _Policy(walk_policy) if walk_policy is not None else None
        self.backend = backend
        self.meta = self.dodge.meta
        self.dt = float(self.meta["control_dt"])
        self.realtime = realtime
        self.recorder = recorder
        self.camera = self.meta["perception"] in ("fixed_camera", "gimbal")
        self.node = PerceptionNode(self.meta["depth"]) if self.camera else None
        self.stats = LoopStats()
        self.mode = "dodge"
        self.blend = 1.0  # weight of the dodge policy
        self.last_action = np.zeros(len(self.dodge.default))
        self.home_xy: np.ndarray | None = None
        self.home_yaw = 0.0
        self._since_ball = 0.0
        self._started = False
        self.last_report = None

    # ------------------------------------------------------------------ observation terms

    def _terms(self, state: RobotState, command: np.ndarray, policy: _Policy) -> dict:
        terms = {"base_ang_vel": state.gyro, "projected_gravity": projected_gravity_np(state.quat),
                 "command": command, "joint_pos": state.q - policy.default, "joint_vel": state.dq,
                 "last_action": self.last_action}
        if "gimbal_angle" in policy.meta["layout"]:
            terms["gimbal_angle"] = np.array([getattr(self.backend, "gimbal_angle", lambda: 0.0)()])
        if policy.meta["perception"] == "state":
            pos, vel = self.backend.ball_state_heading()
            terms["ball_pos_h"], terms["ball_vel_h"] = pos, vel
        return terms

    def _depth_frame(self, stamp: float):
        if not self.camera:
            return None
        depth, mask = self.backend.camera()
        frame, self.last_report = self.node.process(depth, mask, stamp, now=stamp)
        return frame

    def _goto(self, state: RobotState) -> np.ndarray:
        from pacman_rl.eval.benchmark import goto_command

        pos = torch.tensor(self._base_xy(), dtype=torch.float32).unsqueeze(0)
        cmd = goto_command(pos, torch.tensor([yaw_np(state.quat)]), torch.tensor(self.home_xy).unsqueeze(0).float(),
                           torch.tensor([self.home_yaw]))
        return cmd[0].numpy().astype(np.float64)

    def _base_xy(self) -> np.ndarray:
        return np.asarray(getattr(self.backend, "data").qpos[:2]) if hasattr(self.backend, "data") else np.zeros(2)

    # ------------------------------------------------------------------ one tick

    def step(self) -> np.ndarray:
        t0 = time.perf_counter()
        state = self.backend.read_state()
        if self.home_xy is None:
            self.home_xy, self.home_yaw = self._base_xy().copy(), yaw_np(state.quat)
        frame = self._depth_frame(state.stamp)
        zero_cmd = np.zeros(3)
        terms = self._terms(state, zero_cmd, self.dodge)
        build = self.dodge.builder.push if self._started else self.dodge.builder.reset
        obs = build(terms, frame)
        a_dodge = self.dodge.act(obs)
        action = a_dodge
        if self.walk is not None:
            walk_terms = self._terms(state, self._goto(state) if self.mode == "walk" else zero_cmd, self.walk)
            walk_obs = (self.walk.builder.push if self._started else self.walk.builder.reset)(walk_terms)
            a_walk = self.walk.act(walk_obs)
            step = self.dt / BLEND_S
            self.blend = min(1.0, self.blend + step) if self.mode == "dodge" else max(0.0, self.blend - step)
            action = self.blend * a_dodge + (1 - self.blend) * a_walk
        self._started = True
        q_target = self.dodge.default + self.dodge.scale * action
        self.backend.send_targets(q_target)
        self.last_action = action
        self._switch(state)
        latency = time.perf_counter() - t0
        st = self.stats
        st.latencies.append(latency)
        st.overruns += latency > self.dt
        st.targets.append(q_target)
        st.observations.append(obs)
        st.actions.append(a_dodge)
        st.modes.append(self.mode)
        st.blend.append(self.blend)
        if self.recorder is not None:
            self.recorder(self, obs, q_target, frame)
        if self.realtime and latency < self.dt:
            time.sleep(self.dt - latency)
        return q_target

    def _switch(self, state: RobotState) -> None:
        """Walk home after a throw has passed; dodge when home and still."""
        if self.walk is None:
            return
        in_flight = bool(getattr(self.backend, "ball_in_flight", False))
        self._since_ball = 0.0 if in_flight else self._since_ball + self.dt
        if self.mode == "dodge" and not in_flight and 0.0 < self._since_ball <= self.dt and len(self.stats.modes) > 1:
            self.mode = "walk"
        elif self.mode == "walk":
            dist = np.linalg.norm(self._base_xy() - self.home_xy)
            dyaw = abs((yaw_np(state.quat) - self.home_yaw + np.pi) % (2 * np.pi) - np.pi)
            if dist < HOME_POS and dyaw < HOME_YAW and np.linalg.norm(state.dq) < 50 * STILL_SPEED:
                self.mode = "dodge"

    def run(self, seconds: float, throws=None, throw_times=()) -> LoopStats:
        """Run for ``seconds`` of control; throw k of ``throws`` at ``throw_times[k]`` (backend time)."""
        pending = list(enumerate(throw_times))
        steps = int(round(seconds / self.dt))
        try:
            for _ in range(steps):
                now = self.backend.read_state().stamp
                while pending and now >= pending[0][1] - 1e-9:
                    k, _ = pending.pop(0)
                    self.backend.throw(throws, k)
                self.step()
        finally:
            self.shutdown()
        return self.stats

    def shutdown(self) -> None:
        """Ramp the targets linearly to the default pose over ``SHUTDOWN_S``, then close the backend."""
        start = self.dodge.default + self.dodge.scale * self.last_action
        n = max(1, int(round(SHUTDOWN_S / self.dt)))
        for i in range(1, n + 1):
            u = i / n
            self.backend.send_targets((1 - u) * start + u * self.dodge.default)
        self.backend.close()
