"""DodgeEnv: observation layout (SPEC §5), terminations (SPEC §4), hits, resets, the statue floor."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import cpu_config

from pacman_rl.contract import PROPRIO_TERMS, actor_layout
from pacman_rl.envs.dodge import DodgeEnv, fall_state
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.robot import g1
from pacman_rl.rotations import yaw_quat


@pytest.fixture(scope="module")
def env():
    return DodgeEnv(cpu_config(2), freeze_robot=True)


def _actor_after(env, mutate) -> torch.Tensor:
    """The actor vector of world 0 after ``mutate(env)``, history filled with that one frame."""
    mutate(env)
    env.sim.forward()
    return env.observations.build(env._state(), torch.ones(env.num_envs, dtype=torch.bool))["actor"][0].clone()


def test_actor_layout_offsets():
    layout = actor_layout(4, "state")
    expect, offset = {}, 0
    for name, dim in PROPRIO_TERMS:
        expect[name] = (offset, offset + 4 * dim)
        offset += 4 * dim
    assert offset == 384
    expect["ball_pos_h"], expect["ball_vel_h"] = (384, 387), (387, 390)
    assert {k: (s.start, s.stop) for k, s in layout.items()} == expect
    cam = actor_layout(4, "fixed_camera")
    assert (cam["depth"].start, cam["depth"].stop) == (384, 960)
    gimbal = actor_layout(4, "gimbal")
    assert (gimbal["gimbal_angle"].start, gimbal["gimbal_angle"].stop) == (384, 388)
    assert (gimbal["depth"].start, gimbal["depth"].stop) == (388, 964)


def _nudge(field: str, addr: int, delta: float):
    """A mutation adding ``delta`` to world 0's ``sim.<field>[addr]`` (qpos or qvel)."""
    def mutate(env):
        view = getattr(env.sim, field)
        x = view.clone()
        x[0, addr] += delta
        view.copy_(x)
    return mutate


def _qpos_set(addr, delta):
    return _nudge("qpos", addr, delta)


def _qvel_set(addr, delta):
    return _nudge("qvel", addr, delta)


def _tilt(env):
    q = env.sim.qpos.clone()
    q[0, 3:7] = torch.tensor([math.cos(0.1), 0.0, math.sin(0.1), 0.0])  # pitch 0.2 rad, yaw 0
    env.sim.qpos.copy_(q)


def test_each_term_moves_only_its_slice(env):
    ix = env.sim.index
    env.reset_qpos[:] = env.sim.default_qpos  # heading 0, so heading frame = world frame
    env.sim.write_state(torch.ones(2, dtype=torch.bool), env.reset_qpos, torch.zeros_like(env.sim.qvel))
    env.actions.zero_()
    env.commands.zero_()
    base = _actor_after(env, lambda e: None)
    assert base.shape == (env.num_actor_obs,) == (390,)
    knee = g1.JOINT_NAMES.index("left_knee_joint")
    b = ix.ball_qpos.start
    cases = {
        "base_ang_vel": (_qvel_set(4, 0.7), [1]),  # ω_y, body frame
        "projected_gravity": (_tilt, [0, 2]),
        "command": (lambda e: e.commands.__setitem__((0, 2), 0.5), [2]),
        "joint_pos": (_qpos_set(int(ix.joint_qpos[knee]), 0.1), [knee]),
        "joint_vel": (_qvel_set(int(ix.joint_qvel[knee]), 1.0), [knee]),
        "last_action": (lambda e: e.actions.__setitem__((0, 7), 0.3), [7]),
        "ball_pos_h": (_qpos_set(b + 1, 0.4), [1]),
        "ball_vel_h": (_qvel_set(ix.ball_qvel.start + 2, -2.0), [2]),
    }
    for name, (mutate, components) in cases.items():
        env.sim.write_state(torch.ones(2, dtype=torch.bool), env.reset_qpos, torch.zeros_like(env.sim.qvel))
        env.actions.zero_()
        env.commands.zero_()
        moved = (_actor_after(env, mutate) - base).abs() > 1e-6
        slot = env.layout[name]
        expected = torch.zeros_like(moved)
        for f in range(slot.frames):
            for c in components:
                expected[slot.start + f * slot.dim + c] = True
        assert torch.equal(moved, expected), f"{name}: moved {moved.nonzero().flatten().tolist()}"


def test_history_is_term_major_oldest_first(env):
    env.actions.zero_()
    env.observations.build(env._state(), torch.ones(2, dtype=torch.bool))
    for k in range(1, 4):  # three more frames with last_action[0] = 1, 2, 3
        env.actions[:, 0] = float(k)
        obs = env.observations.build(env._state(), torch.zeros(2, dtype=torch.bool))["actor"]
    slot = env.layout["last_action"]
    frames = obs[0, slot.start : slot.stop].reshape(slot.frames, slot.dim)[:, 0]
    assert frames.tolist() == [0.0, 1.0, 2.0, 3.0]
    # reset fills with the newest frame
    obs = env.observations.build(env._state(), torch.tensor([True, False]))["actor"]
    frames0 = obs[0, slot.start : slot.stop].reshape(slot.frames, slot.dim)[:, 0]
    frames1 = obs[1, slot.start : slot.stop].reshape(slot.frames, slot.dim)[:, 0]
    assert frames0.tolist() == [3.0] * 4 and frames1.tolist() == [1.0, 2.0, 3.0, 3.0]


def test_critic_reads_actor_plus_privileged(env):
    from pacman_rl.envs.observations import CRITIC_GROUPS

    obs = env.get_observations()
    assert CRITIC_GROUPS == ("actor", "privileged")
    links = len(env.sim.index.robot_bodies) - 1
    assert obs["privileged"].shape[1] == 3 + 3 + 1 + 1 + 3 + links * (3 + 6 + 3 + 3)


def test_fall_by_height_tilt_and_sustained_collapse():
    cfg = cpu_config(1).env
    dt = 0.02
    upright = torch.tensor([[0.0, 0.0, -1.0]])

    def fall(z, gravity=upright, timer=0.0):
        f, t = fall_state(torch.tensor([z]), gravity, torch.tensor([timer]), dt, cfg)
        return bool(f[0]), float(t[0])

    assert fall(0.44)[0] and not fall(0.46)[0]
    tilt = lambda deg: torch.tensor([[math.sin(math.radians(deg)), 0.0, -math.cos(math.radians(deg))]])  # noqa: E731
    assert fall(0.76, tilt(81.0))[0] and not fall(0.76, tilt(79.0))[0]
    timer, falls = 0.0, []
    for _ in range(20):  # a held squat at 0.50 m
        f, timer = fall(0.50, timer=timer)
        falls.append(f)
    assert falls.index(True) == 15  # 15 steps = 0.30 s is still a dip; the 16th step exceeds 0.3 s
    assert fall(0.60, timer=0.28)[1] == 0.0  # back above 0.55 m: the timer restarts


def test_unactuated_stand_falls_and_is_penalised():
    """Zero action holds the default targets only: the G1 sags and tips over within ~2 s."""
    env = DodgeEnv(cpu_config(2, "env.throws.standing_fraction=1.0", "env.reset_joint_noise=0.0"))
    zero = torch.zeros(2, env.num_actions)
    for k in range(1, 150):  # noqa: B007 -- k is read after the loop
        _, reward, done, extras = env.step(zero)
        if done.any():
            break
    assert done.any() and k < 150
    fell = done.nonzero()[0, 0]
    assert not extras["time_outs"][fell]
    assert reward[fell].item() < -200 * env.dt * 0.9  # the fall penalty, weighted by the control step


def test_time_out_and_nan_worlds_reset():
    env = DodgeEnv(cpu_config(2, "env.episode_length_s=0.1", "env.throws.standing_fraction=1.0"),
                   freeze_robot=True)
    zero = torch.zeros(2, env.num_actions)
    for _ in range(4):
        _, _, done, extras = env.step(zero)
        assert not done.any()
    _, _, done, extras = env.step(zero)
    assert done.all() and extras["time_outs"].all()
    assert (env.episode_length_buf == 0).all()
    q = env.sim.qpos.clone()
    q[1, 10] = float("nan")
    env.sim.qpos.copy_(q)
    env.freeze_robot = False
    obs, _, done, extras = env.step(zero)
    assert done.tolist() == [False, True] and extras["time_outs"][1]
    assert extras["log"]["dodge/nan_resets"].item() == 1.0
    assert torch.isfinite(obs["actor"]).all() and torch.isfinite(env.sim.qpos).all()


def _replay(env, throws, delay=0.06):
    """World i fires throws[i] ``delay`` s after a reset to heading 0, then no more."""
    env.set_throw_schedule(throws.index(torch.arange(env.num_envs).unsqueeze(1)), torch.full((env.num_envs, 1), delay))
    all_worlds = torch.ones(env.num_envs, dtype=torch.bool)
    env._reset(all_worlds)
    q = env.reset_qpos.clone()
    q[:, 3:7] = yaw_quat(torch.zeros(env.num_envs))
    env.reset_qpos[:] = q
    env.sim.write_state(all_worlds, q, torch.zeros_like(env.sim.qvel))
    env.sim.forward()


def _outcomes(env, max_steps=90):
    """Latch, per world, the first throw's outcome: hit (True) or the ball's live time (1.5 s) over
    without a hit (False)."""
    n = env.num_envs
    outcome = torch.full((n,), -1)
    zero = torch.zeros(n, env.num_actions)
    for _ in range(max_steps):
        env.step(zero)
        open_ = outcome < 0
        outcome[open_ & env.last_hit] = 1
        outcome[open_ & ~env.last_hit & env.last_flight_end] = 0
        if (outcome >= 0).all():
            break
    return outcome


def test_ball_at_the_torso_is_a_hit_and_a_wide_throw_is_not():
    env = DodgeEnv(cpu_config(2), freeze_robot=True)
    th = seeded_throws(2, seed=0)
    th.launch_pos[:] = torch.tensor([1.5, 0.0, 1.1])  # ahead, at chest height
    th.aim[0] = torch.tensor([0.0, 0.0, 1.1])  # world 0: at the torso
    th.aim[1] = torch.tensor([0.0, 1.5, 1.1])  # world 1: 1.5 m to the side
    th.up[:] = True
    th.flight_time[:] = 0.3
    _replay(env, th)
    assert _outcomes(env).tolist() == [1, 0]


@pytest.mark.parametrize("perception", ["fixed_camera", "gimbal"])
def test_captured_warp_graphs_match_python_launches(perception):
    """The recorded CPU launch streams (physics, refresh after resets, render) replay exactly what
    launching every kernel from Python computes: observations, hits and resets bit for bit."""
    cfg = cpu_config(4, f"env.perception={perception}", "env.barrier=joint_cbf", "env.throws.interval=[0.4,0.5]",
                     "env.throws.distance=[1.0,1.5]", "env.throws.flight_time=[0.3,0.35]",
                     "env.throws.standing_fraction=0", "env.camera.randomize=false")
    captured, eager = DodgeEnv(cfg), DodgeEnv(cfg)
    eager.sim.graphs = False
    gen = torch.Generator().manual_seed(0)
    hits = resets = 0
    for _ in range(40):
        actions = 0.3 * torch.randn(4, 29, generator=gen)
        obs_c, rew_c, done_c, _ = captured.step(actions)
        obs_e, rew_e, done_e, _ = eager.step(actions)
        assert torch.equal(obs_c["actor"], obs_e["actor"]) and torch.equal(obs_c["privileged"], obs_e["privileged"])
        assert torch.equal(rew_c, rew_e) and torch.equal(done_c, done_e)
        assert torch.equal(captured.last_hit, eager.last_hit)
        hits += int(eager.last_hit.sum())
        resets += int(done_e.sum())
    assert set(captured.sim._graphs) >= {"step", "render"} and all(captured.sim._graphs.values())
    assert hits > 0 and resets > 0  # the comparison covered hits and the reset path
