"""Throw distributions, launch ballistics in the simulator, timers and standing worlds."""

from __future__ import annotations

import math

import numpy as np
import torch

from pacman_rl.config import ThrowCfg
from pacman_rl.envs.launcher import GRAVITY, Launcher, launch_state, omni_flight_time, sample_omni, seeded_throws
from pacman_rl.sim.batched import BatchedSim


def test_seeded_throws_are_reproducible_and_balanced():
    a, b = seeded_throws(100, seed=7), seeded_throws(100, seed=7)
    for key, value in a.as_dict().items():
        assert value == b.as_dict()[key]
    assert int(a.up.sum()) == 50
    assert not torch.equal(a.launch_pos, seeded_throws(100, seed=8).launch_pos)


def test_frontal_distribution_matches_spec():
    cfg = ThrowCfg()
    th = seeded_throws(4000, seed=1, cfg=cfg)
    d = th.launch_pos[:, 0]
    bearing = torch.rad2deg(torch.atan2(th.launch_pos[:, 1], d))
    assert d.min() >= 2.0 and d.max() <= 3.0
    assert bearing.min() >= -25.0 - 1e-4 and bearing.max() <= 25.0 + 1e-4
    up, down = th.up, ~th.up
    assert th.launch_pos[up, 2].min() >= 0.4 and th.launch_pos[up, 2].max() <= 0.9
    assert th.launch_pos[down, 2].min() >= 1.5 and th.launch_pos[down, 2].max() <= 2.3
    assert th.aim[up, 2].min() >= 0.9 and th.aim[up, 2].max() <= 1.3
    assert th.flight_time[up].min() >= 0.58 and th.flight_time.max() <= 0.63
    # DOWN: horizontal launch, flight capped at the time to fall to 0.05 m
    t_fall = torch.sqrt(2 * (th.launch_pos[down, 2] - 0.05) / GRAVITY)
    assert (th.flight_time[down] <= t_fall + 1e-6).all()
    np.testing.assert_allclose(th.aim[down, 2], th.launch_pos[down, 2] - 0.5 * GRAVITY * th.flight_time[down] ** 2,
                               atol=1e-5)
    noise = th.aim[:, :2]
    assert abs(noise.std().item() - 0.1) < 0.01 and abs(noise.mean().item()) < 0.01
    assert 0.05 <= th.radius.min() and th.radius.min() >= 0.075 and th.radius.max() <= 0.125


def test_omni_distribution_hits_the_speed():
    cfg = ThrowCfg(distribution="omni")
    gen = torch.Generator().manual_seed(0)
    th = sample_omni(2000, cfg, gen)
    dist = torch.linalg.norm(th.launch_pos[:, :2], dim=-1)
    assert dist.min() >= 8.0 and dist.max() <= 10.0
    pos, vel, _ = launch_state(th, torch.zeros(2000, 2), torch.zeros(2000), None, physics_dt=0.0)
    speed = torch.linalg.norm(vel, dim=-1)
    assert speed.min() >= 12.0 - 1e-3 and speed.max() <= 15.0 + 1e-3
    assert (th.aim[~th.up, 2] <= 0.7).all() and (th.aim[~th.up, 2] >= 0.3).all()
    # the flatter of the two arcs
    t = omni_flight_time(torch.tensor([9.0]), torch.tensor([-1.0]), torch.tensor([13.0]))
    assert t.item() < 0.8


def test_launch_state_rotates_with_heading():
    th = seeded_throws(8, seed=3)
    base = torch.tensor([[1.0, 2.0]]).repeat(8, 1)
    p0, v0, aim = launch_state(th, base, torch.full((8,), math.pi / 2), None, physics_dt=0.0)
    # heading +90°: "ahead" is world +y, "left" is world −x
    np.testing.assert_allclose(p0[:, 1] - 2.0, th.launch_pos[:, 0], atol=1e-6)
    np.testing.assert_allclose(p0[:, 0] - 1.0, -th.launch_pos[:, 1], atol=1e-6)
    lead = torch.tensor([[0.5, 0.0]]).repeat(8, 1)
    _, _, aim_led = launch_state(th, base, torch.zeros(8), lead, physics_dt=0.0)
    np.testing.assert_allclose(aim_led[:, 0] - (1.0 + th.aim[:, 0]), 0.5 * th.flight_time, atol=1e-6)


def test_ballistic_flight_reaches_the_aim_point(model, index):
    """Drag-free flight in MuJoCo-Warp (robot far away): the ball passes within 2 cm of the aim
    point at the planned flight time, for UP and DOWN throws. The throws are lifted 1 m so that a
    DOWN throw's last centimetres (it arrives at 5 cm, below its own radius) stay clear of the floor."""
    n = 4
    th = seeded_throws(n, seed=11)
    th.launch_pos[:, 2] += 1.0
    th.aim[:, 2] += 1.0
    sim = BatchedSim(model, n, "cpu", substeps=1)
    dt = float(model.opt.timestep)
    base = torch.tensor([[20.0, 20.0]]).repeat(n, 1)  # a robot-free spot of the floor
    pos, vel, aim = launch_state(th, base, torch.zeros(n), None, physics_dt=dt)
    sim.set_ball_radius(torch.ones(n, dtype=torch.bool), th.radius)
    qpos, qvel = sim.qpos.clone(), sim.qvel.clone()
    b, v = index.ball_qpos.start, index.ball_qvel.start
    qpos[:, b : b + 3], qvel[:, v : v + 6] = pos, torch.cat([vel, torch.zeros_like(vel)], -1)
    sim.write_state(torch.ones(n, dtype=torch.bool), qpos, qvel)
    track = [pos.clone()]
    steps = int(math.ceil(th.flight_time.max().item() / dt)) + 1
    for _ in range(steps):
        sim.step()
        track.append(sim.qpos[:, b : b + 3].clone())
    track = torch.stack(track)  # (steps + 1, n, 3), sample k at time k·dt
    for i in range(n):
        t = th.flight_time[i].item()
        k = int(t // dt)
        frac = (t - k * dt) / dt
        at_t = (1 - frac) * track[k, i] + frac * track[k + 1, i]
        miss = torch.linalg.norm(at_t - aim[i]).item()
        print(f"throw {i} ({'UP' if th.up[i] else 'DOWN'}): {100 * miss:.2f} cm from the aim at t = {t:.3f} s")
        assert miss < 0.02


def test_timers_standing_worlds_and_replay():
    cfg = ThrowCfg()
    n = 20000
    launcher = Launcher(cfg, n, "cpu", torch.Generator().manual_seed(0), control_dt=0.02)
    launcher.reset(torch.ones(n, dtype=torch.bool))
    assert abs(launcher.standing.float().mean().item() - 0.2) < 0.01
    assert launcher.timer.min() >= 1.0 and launcher.timer.max() <= 4.0

    # replay: world 0 fires after 0.1 s, world 1 after 0.3 s, then again 0.2 s after the flight ended
    launcher = Launcher(cfg, 2, "cpu", torch.Generator().manual_seed(0), control_dt=0.02)
    th = seeded_throws(4, seed=0)
    sched = th.index(torch.tensor([[0, 1], [2, 3]]))
    launcher.set_schedule(sched, torch.tensor([[0.1, 0.2], [0.3, 0.2]]))
    launcher.reset(torch.ones(2, dtype=torch.bool))
    fired_at = {0: [], 1: []}
    for step in range(60):
        ball = torch.zeros(2, 3)
        ball[0, 0] = 20.0 if step == 20 else 0.0  # world 0's first ball leaves play at step 20
        fire, *_ = launcher.update(ball, torch.zeros(2, 2), torch.zeros(2), torch.zeros(2, 2), 0.005)
        for w in range(2):
            if fire[w]:
                fired_at[w].append(step)
    assert fired_at[0] == [4, 30]  # 5 steps of 0.02 s; then 10 steps after the flight ended at step 20
    assert fired_at[1] == [14]  # live ever after (its 1.5 s live time is not over by step 59)
    assert launcher.throws_fired.tolist() == [2, 1]


def test_random_throws_rearm_at_each_launch_and_replace_a_live_ball():
    """The release's timer: the next throw comes ``interval`` after the previous launch, whether
    or not that ball is still live (a live ball is then replaced: its flight ends)."""
    launcher = Launcher(ThrowCfg(interval=(1.0, 1.0), standing_fraction=0.0, max_flight=1.5), 1, "cpu",
                        torch.Generator().manual_seed(0), control_dt=0.02)
    launcher.reset(torch.ones(1, dtype=torch.bool))
    fired, ended, parked = [], [], []
    for step in range(160):
        fire, _, _, _, park = launcher.update(torch.zeros(1, 3), torch.zeros(1, 2), torch.zeros(1), torch.zeros(1, 2),
                                              0.005)
        if fire[0]:
            fired.append(step)
        if launcher.ended[0]:
            ended.append(step)
        if park[0]:
            parked.append(step)
    assert fired == [49, 99, 149]  # every 50 control steps (1 s) from the reset
    assert ended == [99, 149]  # each live ball is replaced by the next throw (1 s < 1.5 s live time)
    assert parked == []  # replaced, never parked
    assert launcher.in_flight[0]
