"""The 50 Hz deploy loop on the CPU MuJoCo backend (its timing on a fake clock, never the machine's
speed; falls and hits counted once each), and the sim-to-real observation contract."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import LinearPolicy, cpu_config

from pacman_rl.config import EnvCfg, load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.deploy.backend import RobotState
from pacman_rl.deploy.loop import DeployLoop, projected_gravity_np
from pacman_rl.deploy.mujoco_backend import MujocoBackend
from pacman_rl.deploy.observation import ObservationBuilder
from pacman_rl.deploy.perception_node import PerceptionNode
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.robot import g1


def _export(tmp_path, perception: str, scale: float):
    cfg = load_config("base.yaml", [f"env.perception={perception}", "env.camera.supersample=4"])
    layout = actor_layout(4, perception)
    dim = max(s.stop for s in layout.values())
    torch.jit.script(LinearPolicy(dim, scale)).save(str(tmp_path / "policy.pt"))
    (tmp_path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    return tmp_path


class _FakeClock:
    """Wall time, s, that moves only when the loop sleeps or a backend spends it (``advance``)."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds


class _Timed(MujocoBackend):
    """The MuJoCo robot whose state reading costs 5 ms of the fake clock, and 50 ms at read ``late_at``."""

    def __init__(self, clock: _FakeClock, late_at: int | None = None):
        super().__init__()
        self.clock, self.late_at, self.reads = clock, late_at, 0

    def read_state(self):
        self.clock.now += 0.05 if self.reads == self.late_at else 0.005
        self.reads += 1
        return super().read_state()


def test_zero_action_loop_paces_every_step_to_the_period(tmp_path):
    clock = _FakeClock()
    loop = DeployLoop(_export(tmp_path, "state", 0.0), _Timed(clock), realtime=True, clock=clock, sleep=clock.sleep)
    stats = loop.run(10.0)
    assert len(stats.latencies) == 500 and stats.misses == 0
    assert np.allclose(stats.latencies, 0.005)
    # run() reads the state once more per step (throw timing): 5 ms each, inside the 20 ms that step() fills
    assert clock.now == pytest.approx(500 * (loop.dt + 0.005))
    assert np.allclose(np.stack(stats.targets), g1.DEFAULT_JOINT_POS)  # zero action = the default targets


def test_a_late_step_holds_the_last_target_and_counts_a_miss(tmp_path):
    clock = _FakeClock()
    loop = DeployLoop(_export(tmp_path, "state", 0.02), _Timed(clock, late_at=6), realtime=True, clock=clock,
                      sleep=clock.sleep)
    sent = [loop.step() for _ in range(12)]
    stats = loop.stats
    assert stats.misses == 1 and stats.latencies[6] == pytest.approx(0.05)
    with torch.no_grad():
        action = loop.dodge.module(torch.tensor(stats.observations[6], dtype=torch.float32).unsqueeze(0))[0]
    late_target = g1.DEFAULT_JOINT_POS + g1.ACTION_SCALE * action.double().numpy()
    assert not np.array_equal(late_target, sent[5])  # the policy did ask for something new ...
    np.testing.assert_array_equal(sent[6], sent[5])  # ... but the late target was dropped: the last one held
    assert not np.array_equal(sent[7], sent[6])  # the next step, on time, sends its own
    assert clock.now == pytest.approx(11 * loop.dt + 0.05)  # steps on time fill their period; the late one does not


def test_without_realtime_a_slow_step_is_sent_and_nothing_sleeps(tmp_path):
    clock = _FakeClock()
    loop = DeployLoop(_export(tmp_path, "state", 0.02), _Timed(clock, late_at=2), realtime=False, clock=clock,
                      sleep=clock.sleep)
    sent = [loop.step() for _ in range(4)]
    assert loop.stats.misses == 0 and not np.array_equal(sent[2], sent[1])
    assert clock.now == pytest.approx(3 * 0.005 + 0.05)  # timing still measured, no pacing


class _Scripted(MujocoBackend):
    """The MuJoCo robot reporting scripted hit and fall flags, one pair per control step."""

    def __init__(self, hit, fell):
        super().__init__()
        self.hit, self.fell, self.k = hit, fell, -1

    def send_targets(self, q_target):
        super().send_targets(q_target)
        self.k += 1

    def events(self):
        return {"hit": self.hit[self.k], "fell": self.fell[self.k]}


def test_a_fall_counts_once_and_a_throw_hits_once(tmp_path):
    steps = np.arange(100)
    fell = ((20 <= steps) & (steps < 60)) | (steps >= 80)  # down 0.8 s, up again, down to the end
    hit = np.isin(steps, [10, 11, 12, 55, 56])  # each throw's ball touches the robot for a few steps
    loop = DeployLoop(_export(tmp_path, "state", 0.0), _Scripted(hit.tolist(), fell.tolist()), realtime=False)
    stats = loop.run(2.0, seeded_throws(2, seed=0), throw_times=[0.1, 1.0])
    assert (stats.throws, stats.hits, stats.falls) == (2, 2, 2)
    assert stats.summary().endswith("throws 2, hits 2, falls 2")


def test_a_robot_lying_on_the_floor_fell_once(tmp_path):
    """A zero action does not hold the G1 up: it tips over after about 1.5 s and stays down."""
    backend = MujocoBackend()
    loop = DeployLoop(_export(tmp_path, "state", 0.0), backend, realtime=False)
    stats = loop.run(4.0, seeded_throws(1, seed=0), throw_times=[3.5])
    assert backend.data.qpos[2] < EnvCfg().fall_height  # on the floor at the end
    assert stats.falls == 1, stats.summary()


def test_commanded_targets_are_the_policy_of_the_built_observation(tmp_path):
    backend = MujocoBackend()
    loop = DeployLoop(_export(tmp_path, "fixed_camera", 0.02), backend, realtime=False)
    stats = loop.run(5.0, seeded_throws(1, seed=3), throw_times=[1.0])
    module = loop.dodge.module
    saw_ball = False
    for obs, target in zip(stats.observations, stats.targets):
        with torch.no_grad():
            action = module(torch.tensor(obs, dtype=torch.float32).unsqueeze(0))[0].double().numpy()
        np.testing.assert_allclose(target, g1.DEFAULT_JOINT_POS + g1.ACTION_SCALE * action, atol=1e-6)
        saw_ball |= bool((obs[384:384 + 144] < 1.0).any())
    assert saw_ball, "the seeded throw should show up in the depth frames"


def test_deploy_observation_matches_the_training_env():
    """Sim-to-real contract: builder + perception node fed the sim's full-resolution masked depth give
    the training env's actor observation (randomisation off, 4× supersampled camera) to 1e-5."""
    cfg = cpu_config(2, "env.perception=fixed_camera", "env.camera.supersample=4", "env.camera.randomize=false",
                     "env.throws.interval=[0.1,0.2]", "env.throws.standing_fraction=0", "env.reset_joint_noise=0",
                     "env.home.fraction=0", "env.reference_init=0")
    env = DodgeEnv(cfg)
    layout = env.layout
    meta = policy_metadata(cfg, layout, env.num_actor_obs, 0)
    builder, node = ObservationBuilder(meta), PerceptionNode(meta["depth"])
    cam = env.perception.camera
    gen = torch.Generator().manual_seed(0)
    worst, seen, done = 0.0, False, torch.ones(2, dtype=torch.bool)
    for k in range(45):
        if k:
            _, _, done, _ = env.step(0.3 * torch.randn(2, 29, generator=gen))
        ix = env.sim.index
        qpos, qvel = env.sim.qpos[0].double().numpy(), env.sim.qvel[0].double().numpy()
        state = RobotState(q=qpos[ix.joint_qpos], dq=qvel[ix.joint_qvel], quat=qpos[3:7], gyro=qvel[3:6],
                           stamp=k * 0.02)
        terms = {"base_ang_vel": state.gyro, "projected_gravity": projected_gravity_np(state.quat),
                 "command": np.zeros(3), "joint_pos": state.q - g1.DEFAULT_JOINT_POS, "joint_vel": state.dq,
                 "last_action": env.actions[0].double().numpy()}
        depth = cam.masked[0].view(cam.height, cam.width).double().numpy()  # metres, far where not ball
        frame, report = node.process(depth, depth < cfg.env.camera.far, state.stamp, now=state.stamp)
        obs = (builder.reset if done[0] else builder.push)(terms, frame)  # an env reset starts a new history
        expect = env.get_observations()["actor"][0].double().numpy()
        worst = max(worst, float(np.abs(obs - expect).max()))
        seen |= bool((frame < 1.0).any())
    print(f"max |deploy − train| over 45 steps: {worst:.2e}")
    assert seen and worst < 1e-5


def _modes_over_throws(ball_source: str, throws, times, seconds: float):
    """Per control step: the loop's mode, with the published state policy and the CPU walk policy."""
    backend = MujocoBackend()
    loop = DeployLoop("policies/link_cbf_state/export", backend, "results/walk_cpu/export", realtime=False,
                      ball_source=ball_source)
    stats = loop.run(seconds, throws, times)
    assert stats.throws == len(times) == len(stats.throw_steps)
    return stats.modes, stats.throw_steps, stats.switches


def test_on_the_estimators_ball_the_switch_hands_over_at_each_throw_and_back_as_with_the_truth():
    """The robot's own eyes (``--ball-source estimator``): the walk policy hands over at each throw
    (within its flight) and takes the robot back after it, as the truth's switch does, the
    switches within one per throw of the truth's (a ball resting in view after its throw is
    tracked, but not live, so the walk policy keeps the robot). Seed 1's throws (UP, DOWN, UP) come
    into the head camera's view in flight; a low UP throw from the side can stay below and beside
    it until it has passed (seed 5's second), and then no camera-driven switch can hand over."""
    throws = seeded_throws(3, 1)
    times = [1.0, 4.0, 7.0]
    counts = {}
    for source in ("truth", "estimator"):
        modes, fired, counts[source] = _modes_over_throws(source, throws, times, 10.0)
        for k, at in enumerate(fired):
            end = fired[k + 1] if k + 1 < len(fired) else len(modes)
            window = modes[at : at + 31]  # the flight (≤ 0.63 s)
            assert modes[at - 1] == "walk" and "dodge" in window, (source, k)
            after = modes[at + window.index("dodge") : end]
            assert "walk" in after and after[-1] == "walk", (source, k)  # back to the walk policy before the next
    assert abs(counts["estimator"] - counts["truth"]) <= len(times) and counts["estimator"] >= 2 * len(times)
