"""The 50 Hz deploy loop: exported policy (+ optional walk policy) driving a ``RobotBackend``.

Owns the fixed-rate loop and its timing (mean and worst step latency, deadline misses: a step that
overruns the period does not send its late target, the last one is held and the miss counted; the
clock is injectable), the count of a simulated robot's throws, hits and falls (each fall once),
the observation of each policy (through ``ObservationBuilder``, from ``policy.json`` alone), the
perception node between camera and policy, the walk ↔ dodge switch (``switch.ModeSwitch``: the
same rules, tolerances and 0.5 s blend as the benchmark's deployment regime), the base pose from a
``PoseSource`` (ground truth where the backend has it, else leg odometry), and the clean shutdown
that ramps the targets to the default pose. At start it checks the policy's needs against the
backend's capabilities and stops with one line naming what is missing. It talks to a backend only
through the ``RobotBackend`` contract, and imports neither warp nor mujoco_warp.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from pacman_rl.config import EstimatorCfg
from pacman_rl.contract import check_policy, load_policy
from pacman_rl.deploy.backend import BALL_STATE, BASE_POSE, SIMULATED, RobotBackend, RobotState, check_capabilities
from pacman_rl.deploy.ball_source import EstimatorBallSource
from pacman_rl.deploy.joint_filter import JointFilter
from pacman_rl.deploy.observation import ObservationBuilder
from pacman_rl.deploy.perception_node import PerceptionNode
from pacman_rl.deploy.pose import ExternalPose, LegOdometry, PoseSource
from pacman_rl.envs.rewards import fall_onset
from pacman_rl.estimator import check_reads_ball
from pacman_rl.rotations import projected_gravity
from pacman_rl.switch import WALK, ModeSwitch

SHUTDOWN_S = 1.0
"""Ramp to the default pose at shutdown, s."""


def projected_gravity_np(quat: np.ndarray) -> np.ndarray:
    """Gravity direction in the pelvis frame for one (4,) w x y z quaternion (the training formula)."""
    return projected_gravity(np.asarray(quat, dtype=np.float64))


@dataclass
class LoopStats:
    """Per-step wall latency (policy + perception + backend step), deadline misses, and what happened."""

    latencies: list[float] = field(default_factory=list)
    misses: int = 0
    """Steps that overran the control period (their target was not sent: the last one was held)."""
    targets: list[np.ndarray] = field(default_factory=list)
    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    """The dodge policy's action each step (zeros where the walk policy acted alone and it did not run)."""
    modes: list[str] = field(default_factory=list)
    blend: list[float] = field(default_factory=list)
    throws: int = 0
    hits: int = 0
    """Throws that touched the robot (a throw hits once, however long its contact lasts)."""
    falls: int = 0
    """Falls, each counted once (``rewards.fall_onset``: a robot that stays down fell once)."""
    switches: int = 0
    """Walk ↔ dodge mode changes."""
    throw_steps: list[int] = field(default_factory=list)
    """Per throw ``run`` fired: the index (into ``modes``) of the first step it flew."""
    filter_acting: int | None = None
    """With the +filter: steps on which its projection changed the target (None: no filter)."""
    interrupted: bool = False
    """The run was stopped by Ctrl-C (after the shutdown ramp)."""

    def summary(self) -> str:
        lat = 1e3 * np.array(self.latencies or [0.0])
        line = ("interrupted (Ctrl-C): " if self.interrupted else "") + (
            f"{len(self.latencies)} steps, latency mean {lat.mean():.2f} ms, worst {lat.max():.2f} ms, "
            f"deadline misses {self.misses}, mode switches {self.switches}")
        line += f", filter acting on {self.filter_acting} steps" if self.filter_acting is not None else ""
        return line + (f", throws {self.throws}, hits {self.hits}, falls {self.falls}" if self.throws else "")


class _Policy:
    def __init__(self, path):
        self.module, self.meta = load_policy(path)
        self.builder = ObservationBuilder(self.meta)
        check_policy(self.module, int(self.meta["obs_dim"]), str(path), "observation its policy.json describes")
        self.default = np.asarray(self.meta["default_joint_pos"])
        self.scale = np.asarray(self.meta["action_scale"])
        for _ in range(3):  # TorchScript profiles its first calls: keep that out of the control loop
            self.act(np.zeros(int(self.meta["obs_dim"])))

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.module(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].numpy().astype(np.float64)


def goto_commands(xy, yaw: float, home_xy, home_yaw: float) -> np.ndarray:
    """The go-to controller's command toward the station (``switch.goto_command``), for one robot:
    the walking-dodge policy's command source when nobody holds a joystick."""
    from pacman_rl.switch import goto_command

    t = lambda x: np.asarray(x, dtype=np.float64).reshape(1, -1)  # noqa: E731
    return goto_command(t(xy), np.array([yaw], dtype=np.float64), t(home_xy), np.array([home_yaw]))[0]


def constant_command(vx: float, vy: float, wz: float):
    """A command source that always gives (vx, vy, ωz) (a joystick held still)."""
    command = np.array([vx, vy, wz], dtype=np.float64)
    return lambda xy, yaw, home_xy, home_yaw: command


def spin_sleep(seconds: float) -> None:
    """Wait ``seconds`` without sleeping (a busy wait on ``time.perf_counter``): the control core stays
    awake between steps, for a loop on a core of its own (``taskset``/``isolcpus``), as real-time
    control loops run. A step after a real sleep starts on a core the OS has let idle, with cold
    caches: on this repository's 2-core VM it costs 2.2× a step run right after the last, and the
    busy wait did not bring that back there (``bench_deploy.py --wait spin``: 5.16 against 5.09 ms)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


class DeployLoop:
    """Drive ``backend`` with the dodge policy at ``policy`` (and a walk policy between throws).

    ``pose_source``: where the base is for the walk home; default: the backend's ground truth
    (``BASE_POSE``) where it has one, else ``LegOdometry``. ``clock`` (s) times each step and
    ``sleep`` fills the rest of its period; tests pass a fake pair.

    ``commands`` (one policy that walks and dodges, no walk policy): a callable ``(xy (2,), yaw,
    home_xy (2,), home_yaw) → (vx, vy, ωz)`` giving the body-frame velocity command of each step's
    observation (a joystick on the G1; ``goto_commands`` walks the robot back to where it started);
    the policy acts alone throughout and no switch is made. Without it and without a walk policy
    the command is zero (the paper's dodge policy standing).
    """

    def __init__(self, policy, backend: RobotBackend, walk_policy=None, realtime: bool = True, recorder=None,
                 pose_source: PoseSource | None = None, clock=time.perf_counter, sleep=time.sleep,
                 ball_source: str = "truth", estimator_cfg: EstimatorCfg | None = None,
                 barrier_filter: bool = False, handover: str = "throw", commands=None):
        self.dodge = _Policy(policy)
        self.walk = _Policy(walk_policy) if walk_policy is not None else None
        if commands is not None and self.walk is not None:
            raise ValueError("a command source is for one policy that walks and dodges: give no --walk-policy")
        self.commands = commands
        """The velocity command of the one walking-dodge policy (None: zero)."""
        self.command = np.zeros(3)
        """This step's command in the policy's observation."""
        self.backend = backend
        self.meta = self.dodge.meta
        check_capabilities(self.meta, backend, ball_source, barrier_filter)
        if self.walk is not None and self.walk.meta.get("perception") != "none":
            raise ValueError(f"--walk-policy: a walk policy has perception 'none', "
                             f"this one has {self.walk.meta.get('perception')!r}")
        self.dt = float(self.meta["control_dt"])
        self.realtime = realtime
        self.clock, self.sleep = clock, sleep
        self.recorder = recorder
        caps = backend.capabilities
        self.camera = self.meta["perception"] in ("fixed_camera", "gimbal")
        self.node = PerceptionNode(self.meta["depth"]) if self.camera else None
        if self.node is not None:
            self.node.warm_up(backend.camera()[0].shape)
        self.ball_source = ball_source
        check_reads_ball(self.meta["perception"], ball_source, barrier_filter, "--filter")
        self.estimator: EstimatorBallSource | None = None
        """The ball from the backend's camera: a state policy's ball and the +filter's
        (``ball_source="estimator"``), and, with a walk policy, what the switch decides from
        where the ball comes from the robot's own eyes (a camera policy, or the estimator)."""
        if ball_source == "estimator" or (self.camera and self.walk is not None):
            self.estimator = EstimatorBallSource(backend.camera, float(self.meta["depth"]["fovy"]), self.dt,
                                                 estimator_cfg, where=backend.name)
        self.filter = JointFilter(self.dt, ball_radius=self.estimator.cfg.ball_radius if self.estimator else None
                                  ) if barrier_filter else None
        """The +filter: the Joint-CBF projection of each target (``barrier_filter``)."""
        self.pose = pose_source or (ExternalPose(backend.base_pose) if BASE_POSE in caps else LegOdometry())
        self.true_ball = None
        """The backend's ball state read this step (for recordings; None where it has none)."""
        # without a walk policy the dodge policy acts alone, and the switch (station: dodge at weight 1) says so
        self.switch = ModeSwitch(1, self.dt, "numpy", handover=handover if self.walk is not None else "station")
        """Walk ↔ dodge (with a walk policy): by default the paper's hand-over, the walk policy
        keeping the robot until a throw is detected (``switch.HANDOVERS``)."""
        self.stats = LoopStats(filter_acting=0 if self.filter is not None else None)
        self.last_action = np.zeros(len(self.dodge.default))
        self.last_target: np.ndarray | None = None
        self.home_xy = np.zeros(2)
        self.home_yaw = 0.0
        self._started = False
        self._fallen = np.zeros(1, dtype=bool)
        self._throw_hit = False
        self.last_report = None

    @property
    def mode(self) -> str:
        return "walk" if int(self.switch.mode[0]) == WALK else "dodge"

    @property
    def blend(self) -> float:
        """Weight of the dodge policy's action."""
        return float(self.switch.weight[0])

    # ------------------------------------------------------------------ observation terms

    def _terms(self, state: RobotState, command: np.ndarray, policy: _Policy, ball) -> dict:
        terms = {"base_ang_vel": state.gyro, "projected_gravity": projected_gravity_np(state.quat),
                 "command": command, "joint_pos": state.q - policy.default, "joint_vel": state.dq,
                 "last_action": self.last_action}
        if "gimbal_angle" in policy.meta["layout"]:
            terms["gimbal_angle"] = np.array([self.backend.gimbal_angle()])
        if policy.meta["perception"] == "state":
            terms["ball_pos_h"], terms["ball_vel_h"] = ball.pos_h, ball.vel_h
        return terms

    def _depth_frame(self, image, now: float):
        """The node's frame of this step's camera reading: (depth, mask) taken now, or (depth, mask,
        stamp) with the capture time on the backend's clock (a real camera: its staleness is gated)."""
        if not self.camera:
            return None
        depth, mask = image[0], image[1]
        stamp = float(image[2]) if len(image) > 2 else now
        frame, self.last_report = self.node.process(depth, mask, stamp, now=now)
        return frame

    # ------------------------------------------------------------------ one tick

    def step(self) -> np.ndarray:
        t0 = self.clock()
        state = self.backend.read_state()
        caps = self.backend.capabilities
        image = self.backend.camera() if (self.camera or self.estimator is not None) else None
        frame = self._depth_frame(image, state.stamp)
        walking = self.walk is not None
        if walking or self.estimator is not None or self.commands is not None:
            if not self._started:
                self.pose.reset(state)
            xy, yaw = self.pose.update(state)
            if not self._started:
                self.home_xy, self.home_yaw = xy.copy(), yaw
                if self.estimator is not None:
                    self.estimator.reset(xy)
        seen = self.estimator.update(state, xy, image) if self.estimator is not None else None
        if self.ball_source == "estimator":
            ball = seen
            if self.recorder is not None and BALL_STATE in caps:  # the truth beside it, same instant
                self.true_ball = self.backend.ball_state()
        else:
            ball = self.backend.ball_state() if BALL_STATE in caps else None
            self.true_ball = ball
        if walking:  # who acts now: the switch decides from this step's pose and ball (switch.HANDOVERS)
            t = lambda x: np.asarray(x, dtype=np.float64).reshape(1, -1)  # noqa: E731  (numpy: one robot)
            pos, yaw_t = t(xy), np.array([yaw], dtype=np.float64)
            home, home_yaw = t(self.home_xy), np.array([self.home_yaw], dtype=np.float64)
            before = int(self.switch.mode[0])
            # a live throw (switch.live_track): by the robot's own eyes where it has them, else the ball state
            live = (seen if seen is not None else ball).live
            self.switch.update(np.array([bool(live)]), pos, yaw_t, home, home_yaw)
            self.stats.switches += int(self.switch.mode[0]) != before
        if self.commands is not None:
            self.command = np.asarray(self.commands(xy, yaw, self.home_xy, self.home_yaw), dtype=np.float64)
        build = self.dodge.builder.push if self._started else self.dodge.builder.reset
        obs = build(self._terms(state, self.command, self.dodge, ball), frame)
        # the walk policy alone (its mode, the dodge weight at 0, and the blend only moves it down): the
        # dodge policy's history goes on, its forward is not needed
        walk_alone = walking and int(self.switch.mode[0]) == WALK and float(self.switch.weight[0]) <= 0.0
        a_dodge = np.zeros(len(self.dodge.default)) if walk_alone else self.dodge.act(obs)
        action = a_dodge
        if walking:
            command = self.switch.command(pos, yaw_t, home, home_yaw)[0]
            walk_obs = (self.walk.builder.push if self._started else self.walk.builder.reset)(
                self._terms(state, command, self.walk, ball))
            # the walk policy's action counts unless the dodge policy acts alone (its weight 1, in its mode)
            alone = int(self.switch.mode[0]) != WALK and float(self.switch.weight[0]) >= 1.0
            a_walk = np.zeros_like(a_dodge) if alone else self.walk.act(walk_obs)
            action = self.switch.mix(t(a_dodge), t(a_walk))[0]
        self._started = True
        q_target = self.dodge.default + self.dodge.scale * action
        if self.filter is not None:  # +filter: the Joint-CBF projection of the target, with this step's ball
            q_target = self.filter(state, q_target, ball)
            self.stats.filter_acting += bool(self.filter.last.acting[0])
        q_target = self._within_limits(q_target)
        latency = self.clock() - t0
        late = self.realtime and latency > self.dt and self.last_target is not None
        sent = self.last_target if late else q_target  # a late target is dropped: hold the last one
        self.backend.send_targets(sent)
        self.last_target = sent
        self.last_action = action
        self._account(latency, late, sent, obs, a_dodge, frame)
        if self.realtime and latency < self.dt:
            self.sleep(self.dt - latency)
        return sent

    def _within_limits(self, q_target: np.ndarray) -> np.ndarray:
        """Targets clipped to the backend's ``target_limits`` (a robot that refuses targets past
        its joint limits); unchanged where it has none."""
        limits = self.backend.target_limits
        return q_target if limits is None else np.clip(q_target, limits[:, 0], limits[:, 1])

    def _account(self, latency, late, target, obs, a_dodge, frame) -> None:
        st = self.stats
        st.latencies.append(latency)
        st.misses += late
        st.targets.append(target)
        st.observations.append(obs)
        st.actions.append(a_dodge)
        st.modes.append(self.mode)
        st.blend.append(self.blend)
        if SIMULATED in self.backend.capabilities:
            ev = self.backend.events()
            st.hits += ev["hit"] and not self._throw_hit
            self._throw_hit |= ev["hit"]
            fallen = np.array([ev["fell"]])
            st.falls += int(fall_onset(fallen, self._fallen)[0])
            self._fallen = fallen
        if self.recorder is not None:
            self.recorder(self, obs, target, frame)

    def run(self, seconds: float, throws=None, throw_times=()) -> LoopStats:
        """Run for ``seconds`` of control; throw k of ``throws`` at ``throw_times[k]`` (backend time;
        simulated backends only). A Ctrl-C ends it early: the targets ramp to the default pose and
        the stats so far come back (``interrupted``)."""
        pending = list(enumerate(throw_times))
        steps = int(round(seconds / self.dt))
        try:
            for _ in range(steps):
                now = self.backend.read_state().stamp
                while pending and now >= pending[0][1] - 1e-9:
                    k, _ = pending.pop(0)
                    self.backend.throw(throws, k)
                    self.stats.throws += 1
                    self.stats.throw_steps.append(len(self.stats.modes))
                    self._throw_hit = False
                self.step()
        except KeyboardInterrupt:
            self.stats.interrupted = True
        finally:
            self.shutdown()
        return self.stats

    def shutdown(self) -> None:
        """Ramp the targets linearly to the default pose over ``SHUTDOWN_S``, then close the backend."""
        start = self.last_target if self.last_target is not None else self.dodge.default
        n = max(1, int(round(SHUTDOWN_S / self.dt)))
        for i in range(1, n + 1):
            u = i / n
            self.backend.send_targets(self._within_limits((1 - u) * start + u * self.dodge.default))
        self.backend.close()
