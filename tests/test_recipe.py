"""The training recipe of the release (SPEC §1, §6–§8), item by item: each test fails when its item
is broken (parked ball, motion-prior strength, world mix, reference-state init, randomisation,
Joint-CBF in training, hits, PPO details, learning curves)."""

from __future__ import annotations

import csv
import math
import re

import pytest
import torch
from conftest import cpu_config
from rsl_rl.modules import EmpiricalNormalization

from pacman_rl.config import ThrowCfg, load_config
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import Throws
from pacman_rl.envs.perception import FRAME_H, FRAME_W, Clutter, normalize_depth, randomize_depth
from pacman_rl.robot import g1
from pacman_rl.switch import goto_command

TINY = ["device=cpu", "train.actor_hidden_dims=[32,32]", "train.critic_hidden_dims=[32,32]",
        "train.amp.hidden_dims=[32,32]", "train.amp.pairs_per_step=1", "train.save_interval=1"]


def _zero(env):
    return torch.zeros(env.num_envs, env.num_actions)


# ---------------------------------------------------------------------------- 1. the parked ball


N_PARKED = 8
"""Worlds of the parked-ball test (16 before: 1.45 σ near and 0.098 σ far; 8: 1.89 and 0.118, the
same verdict at half the steps)."""


def _in_flight_span(park_offset) -> float:
    """Span (max − min) of the normalised in-flight ball distance ahead, with a normaliser fitted to
    the whole rollout as rsl-rl's observation normaliser is."""
    env = DodgeEnv(cpu_config(N_PARKED, "env.throws.interval=[0.8,1.2]", "env.throws.standing_fraction=0.0",
                              f"env.throws.park_offset={list(park_offset)}"), freeze_robot=True)
    slot = env.layout["ball_pos_h"]
    samples, live = [], []
    for _ in range(120):
        obs, *_ = env.step(_zero(env))
        samples.append(obs["actor"][:, slot.start : slot.stop].clone())
        live.append(env.launcher.in_flight.clone())
    x, live = torch.cat(samples), torch.cat(live)
    norm = EmpiricalNormalization(3, until=None)
    norm.update(x)
    z = norm(x)[live, 0]
    return float(z.max() - z.min())


def test_parked_ball_keeps_the_in_flight_ball_visible_to_the_normaliser():
    near = _in_flight_span(ThrowCfg().park_offset)
    far = _in_flight_span((-50.0, 0.0, 0.125))  # the old parking spot
    print(f"in-flight span of the normalised ball distance: parked near {near:.2f} σ, parked at -50 m {far:.3f} σ")
    assert near >= 0.5
    assert far < 0.2  # what the old parking did to the state oracle


# ---------------------------------------------------------------------------- 2. the motion prior


def test_amp_reward_is_half_task_plus_half_of_half_style_not_times_dt():
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("link_cbf_state.yaml", [*TINY, "env.num_envs=4", "train.amp=true"])
    env = DodgeEnv(cfg, amp_features=True)
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    alg = runner.alg
    obs = env.get_observations()
    with torch.inference_mode():
        actions = alg.act(obs)
        obs, rewards, dones, extras = env.step(actions)
        style = alg.amp.discriminator.style_reward(torch.cat([alg._amp_state, extras["amp_next"]], -1))
        alg.process_env_step(obs, rewards, dones, extras)
    stored = alg.storage.rewards[0, :, 0]
    torch.testing.assert_close(stored, 0.5 * rewards + 0.5 * (0.5 * style))
    assert (style > 0.05).any()  # the style term is of order 1 per step, not × dt


def test_discriminator_size_weight_decay_and_pairs_per_iteration():
    from pacman_rl.rl.amp import AMPDiscriminator
    from pacman_rl.rl.train import amp_config

    full = amp_config(load_config("link_cbf_state.yaml"), 199, 8192, 24)
    assert full["hidden_dims"] == [1024, 512, 256] and full["weight_decay"] == [1e-3, 1e-2]
    assert full["pairs_per_iteration"] >= 40_000  # at 8192 worlds (the release: ~49 k)
    small = amp_config(load_config("link_cbf_state.yaml"), 199, 1024, 24)
    assert amp_config(load_config("link_cbf_state.yaml"), 199, 8192, 4)["pairs_per_iteration"] * 6 == 49152
    assert small["pairs_per_iteration"] * 8 == full["pairs_per_iteration"]  # scales with the worlds
    disc = AMPDiscriminator(398, full["hidden_dims"])
    trunk, head = disc.parameter_groups(full["weight_decay"])
    assert head["weight_decay"] == 1e-2 and trunk["weight_decay"] == 1e-3
    assert [p.shape for p in head["params"]] == [torch.Size([1, 256]), torch.Size([1])]
    assert len(trunk["params"]) == 6


# ---------------------------------------------------------------------------- 3. world mix


def test_world_mix_ball_free_stay_and_walk_home():
    env = DodgeEnv(cpu_config(1000))
    standing, home = env.launcher.standing, env.home_world
    assert abs(standing.float().mean().item() - 0.2) < 0.05
    assert not (standing & home).any()
    assert abs(home[~standing].float().mean().item() - 0.5) < 0.06
    assert "base_height" not in env._reward_terms  # the release dropped the row
    assert {"track_lin_vel", "track_ang_vel"} <= set(env._reward_terms)


def test_walk_home_command_is_a_clipped_p_controller():
    pos = torch.tensor([[0.2, 0.0], [3.0, -4.0], [0.0, 0.0]])
    yaw = torch.tensor([0.0, 0.0, 0.5])
    cmd = goto_command(pos, yaw, torch.zeros(3, 2), torch.zeros(3), 1.5, 1.5, (math.inf, math.inf, 1.5), 1.3)
    torch.testing.assert_close(cmd[0], torch.tensor([-0.3, 0.0, 0.0]))  # kp 1.5 on a 0.2 m error
    torch.testing.assert_close(cmd[1, :2], 1.3 * torch.tensor([-0.6, 0.8]))  # norm clipped to 1.3 m/s
    torch.testing.assert_close(cmd[2], torch.tensor([0.0, 0.0, -0.75]))  # 1.5 × the heading error

    env = DodgeEnv(cpu_config(2, "env.throws.standing_fraction=0.0", "env.reset_yaw=false"), freeze_robot=True)
    env.home_world.copy_(torch.tensor([True, False]))
    q = env.sim.qpos.clone()
    q[:, 0] += 0.4  # both robots 0.4 m ahead of home
    env.sim.qpos.copy_(q)
    env._update_commands(torch.zeros(2, dtype=torch.bool))
    torch.testing.assert_close(env.commands, torch.tensor([[-0.6, 0.0, 0.0], [0.0, 0.0, 0.0]]), atol=1e-4, rtol=0)
    obs = env.observations.build(env._state(), torch.ones(2, dtype=torch.bool))["actor"]
    s = env.layout["command"]
    assert obs[0, s.stop - 3] == pytest.approx(-0.6, abs=1e-4) and (obs[1, s.start : s.stop] == 0).all()
    # tracking rows pay only in walk-home worlds; foot slip counts only under a command
    st = dict(env._state(), throw=torch.zeros(2, dtype=torch.bool), fall=torch.zeros(2, dtype=torch.bool))
    lin = env._reward_terms["track_lin_vel"][1](st)
    assert lin[0] > 0 and lin[1] == 0
    qv = env.sim.qvel.clone()
    qv[:, 0] = 0.5  # both robots sliding forward with their feet on the floor
    env.sim.qvel.copy_(qv)
    env.sim.forward()
    env.sim.foot_contact.fill_(1)
    slip = env._reward_terms["foot_slip"][1](st)
    assert slip[0] > 0 and slip[1] == 0


# ---------------------------------------------------------------------------- 4. reference-state init


def test_reference_state_init_starts_from_clip_frames():
    from pacman_rl.motions.features import load_motion_library

    lib = load_motion_library()
    ref = DodgeEnv(cpu_config(6, "env.reference_init=1.0"), freeze_robot=True)
    q = ref.sim.qpos[:, ref._jq]
    gap = torch.cdist(q, lib.states["joint_pos"], compute_mode="donot_use_mm_for_euclid_dist").min(dim=1)
    assert (gap.values < 1e-5).all()
    frame = gap.indices
    torch.testing.assert_close(ref.sim.qpos[:, 2], lib.states["root_height"][frame])
    torch.testing.assert_close(ref.sim.qvel[:, ref._jv], lib.states["joint_vel"][frame])
    speed = lib.states["root_lin_vel_w"][frame].norm(dim=-1)
    torch.testing.assert_close(ref.sim.qvel[:, :3].norm(dim=-1), speed)  # the heading turn keeps the speed
    stand = DodgeEnv(cpu_config(6, "env.reference_init=0.0"), freeze_robot=True)
    offset = stand.sim.qpos[:, stand._jq] - torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32)
    assert offset.abs().max() <= 0.05 + 1e-6 and (stand.sim.qvel == 0).all()


# ---------------------------------------------------------------------------- 5. randomisation


def test_pushes_bias_friction_com_and_noise():
    knobs = ["env.randomization.noise_ang_vel=0", "env.randomization.noise_gravity=0",
             "env.randomization.noise_joint_pos=0", "env.randomization.noise_joint_vel=0"]
    env = DodgeEnv(cpu_config(64, "env.randomization.enabled=true", *knobs), freeze_robot=True)
    rc = env.cfg.env.randomization
    bias = env.encoder_bias
    assert bias.abs().max() <= rc.encoder_bias and bias.std() > 0.25 * rc.encoder_bias
    obs = env.observations.build(env._state(), torch.ones(64, dtype=torch.bool))["actor"]
    s = env.layout["joint_pos"]
    read = obs[:, s.stop - 29 : s.stop]  # newest frame
    true = env.sim.qpos[:, env._jq] - env.default_joint_pos
    torch.testing.assert_close(read - true, bias)
    friction = env.sim.geom_friction[:, env._foot_geoms, 0]
    assert friction.min() >= 0.3 and friction.max() <= 1.2 and friction[:, 0].std() > 0.1
    assert (friction == friction[:, :1]).all()  # one sole friction per world
    offset = env.sim.body_ipos[:, env._torso] - env._torso_ipos
    assert (offset.abs() <= torch.tensor(rc.torso_com_offset) + 1e-6).all() and offset.std(0).min() > 0.005
    # a push: only where the timer ran out, within the ranges
    env.push_timer.copy_(torch.where(torch.arange(64) < 32, 0.01, 10.0))
    env.sim.qvel.zero_()
    env._push()
    kicked = env.sim.qvel[:, :3]
    assert (kicked[32:] == 0).all() and (kicked[:32].abs().sum(-1) > 0).all()
    assert (kicked[:32].abs() <= torch.tensor(rc.push_lin_vel)).all()
    assert (env.push_timer[:32] >= 1.0).all()  # re-armed 1–3 s ahead
    # observation noise, bounded by its knob
    noisy = DodgeEnv(cpu_config(64, "env.randomization.enabled=true", "env.randomization.encoder_bias=0"),
                     freeze_robot=True)
    a = noisy.observations.frame(noisy._state())
    b = noisy.observations.frame(noisy._state())
    assert ((a - b)[:, 9:38].abs().max() <= 2 * 0.01 + 1e-6) and ((a - b)[:, 9:38].abs().max() > 0.005)
    assert ((a - b)[:, 38:67].abs().max() <= 2 * 0.5 + 1e-6) and ((a - b)[:, 0:3].abs().max() > 0.05)
    # the benchmark's config turns all of it off
    clean = DodgeEnv(cpu_config(4, "env.randomization.enabled=false"), freeze_robot=True)
    assert (clean.encoder_bias == 0).all() and torch.equal(clean.observations.frame(clean._state()),
                                                           clean.observations.frame(clean._state()))


def test_depth_offset_is_coherent():
    base = load_config("base.yaml").env.camera
    import dataclasses

    only_offset = dataclasses.replace(base, ball_dropout=0.0, pixel_dropout=0.0, depth_jitter=0.0, edge_flicker=0.0)
    clean = torch.full((8, FRAME_H, FRAME_W), 5.0)
    clean[:, 3:6, 6:9] = 2.0  # a ball
    out = randomize_depth(clean, 5.0, only_offset, torch.Generator().manual_seed(0))
    shift = (out - clean)[:, 3:6, 6:9].reshape(8, -1)
    assert (shift == shift[:, :1]).all() and shift.abs().max() <= 0.15  # one offset per frame
    assert shift[:, 0].std() > 0.03 and (out[:, 0] == 5.0).all()


def test_clutter_statistics_of_spec_5():
    """Up to 3 blobs in 60 % of the worlds, each present with probability 0.5, centred uniformly
    (the centre lane too), half-sizes 4–12 % of the frame, depths 0.1–0.9 normalised."""
    cfg = load_config("base.yaml").env.camera
    n = 20000
    clutter = Clutter(n, cfg, 54.0, torch.Generator().manual_seed(0), "cpu")
    clutter.reset(torch.ones(n, dtype=torch.bool))
    blobs = clutter.present.sum(-1).float()
    assert abs(blobs.mean().item() - 0.6 * 3 * 0.5) < 0.03
    assert abs((blobs > 0).float().mean().item() - 0.6 * (1 - 0.5**3)) < 0.015
    assert blobs.max() == 3
    size = torch.tensor([FRAME_W, FRAME_H], dtype=torch.float32)
    frac = clutter.half[clutter.present] / size
    assert frac.min() >= 0.04 and frac.max() <= 0.12 and abs(frac.mean().item() - 0.08) < 0.002
    centre = clutter.centre[clutter.present] / size
    assert centre.min() >= 0 and centre.max() < 1 and (centre.mean(0) - 0.5).abs().max() < 0.01
    norm = (clutter.depth[clutter.present] - cfg.near) / (cfg.far - cfg.near)
    assert norm.min() >= 0.1 - 1e-4 and norm.max() <= 0.9 + 1e-4
    frame = clutter.frame()
    assert ((frame < cfg.far).flatten(1).any(-1).float().mean() - 0.5).abs() < 0.1  # most cluttered worlds show it
    assert (frame[:, 4, 7:9] < cfg.far).any()  # the centre lane is cluttered too


def test_clutter_wobbles_within_its_bounds_as_its_geometry_says():
    cfg = load_config("base.yaml").env.camera
    n = 400
    clutter = Clutter(n, cfg, 54.0, torch.Generator().manual_seed(1), "cpu")
    clutter.reset(torch.ones(n, dtype=torch.bool))
    clutter.step()
    first_lateral, first_depth = clutter.shift.clone(), clutter.dz.clone()
    assert abs(first_lateral.std().item() - 0.1) < 0.01 and abs(first_depth.std().item() - 0.03) < 0.003
    for _ in range(400):
        clutter.step()
    assert clutter.shift.abs().max() <= 1.0 and clutter.dz.abs().max() <= 0.2
    assert clutter.shift.abs().max() > 0.9 and clutter.dz.abs().max() > 0.18  # the walks reach their bounds
    # one blob at 2 m, 0.5 m to the right and 0.25 m up: the image moves by focal × shift / depth pixels
    one = Clutter(1, cfg, 54.0, torch.Generator().manual_seed(2), "cpu")
    one.present[:] = False
    one.present[0, 0] = True
    one.centre[0, 0] = torch.tensor([8.0, 4.5])
    one.half[0, 0] = torch.tensor([0.6, 0.6])
    one.depth[0, 0] = 2.0
    before = (one.frame()[0] < cfg.far).nonzero().float().mean(0)  # (row, column)
    one.shift[0, 0] = torch.tensor([0.5, 0.25])
    after = (one.frame()[0] < cfg.far).nonzero().float().mean(0)
    focal = 4.5 / math.tan(math.radians(27.0))
    assert torch.allclose(after - before, torch.tensor([-0.25 * focal / 2.0, 0.5 * focal / 2.0]), atol=0.51)


def test_clutter_in_the_env_moves_every_step_and_is_new_after_a_reset():
    env = DodgeEnv(cpu_config(8, "env.perception=fixed_camera", "env.throws.standing_fraction=1.0",
                              "env.camera.clutter_fraction=1.0"), freeze_robot=True)
    clutter = env.perception.clutter
    assert clutter.present.any()
    first, depth = clutter.shift.clone(), clutter.depth.clone()
    env.step(_zero(env))
    assert not torch.equal(clutter.shift, first) and torch.equal(clutter.depth, depth)  # wobbles, same blobs
    env.perception.update(torch.ones(8, dtype=torch.bool), env.launcher.in_flight)
    assert not torch.equal(clutter.depth, depth)  # new blobs after a reset
    seen = env.get_observations()["actor"][:, env.layout["depth"].start:]
    assert (seen < 1.0).any()  # the blobs are in the observation


# ---------------------------------------------------------------------------- 7. Joint-CBF gate


def test_joint_cbf_senses_within_range_and_uses_the_release_values():
    from pacman_rl.envs.barriers import threat_gate

    b = load_config("base.yaml").env.barriers
    assert (b.buffer, b.joint_alpha, b.urgency_max, b.urgency_time, b.sensing_range) == (0.25, 1.5, 2.0, 0.4, 4.0)
    live = torch.ones(3, dtype=torch.bool)
    vel = torch.tensor([[-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [0.0, 0.0, -5.0]])
    rel = torch.tensor([[3.0, 0.0, 0.5], [4.5, 0.0, 0.5], [1.0, 0.0, 0.5]])
    assert threat_gate(live, vel, 0.5, rel, 4.0).tolist() == [True, False, False]  # too far; falling straight down


# ---------------------------------------------------------------------------- 8. hits


def _ball_at(env, world, pos, vel):
    """Put world ``world``'s ball live at ``pos`` with ``vel`` (between steps)."""
    th = Throws(torch.zeros(env.num_envs, 3), torch.zeros(env.num_envs, 3), torch.ones(env.num_envs),
                torch.full((env.num_envs,), 0.1), torch.zeros(env.num_envs, dtype=torch.bool))
    mask = torch.arange(env.num_envs) == world
    env.launch(mask, th)
    ix = env.sim.index
    q, v = env.sim.qpos.clone(), env.sim.qvel.clone()
    q[world, ix.ball_qpos.start : ix.ball_qpos.start + 3] = torch.tensor(pos)
    v[world, ix.ball_qvel.start : ix.ball_qvel.start + 3] = torch.tensor(vel)
    env.sim.qpos.copy_(q)
    env.sim.qvel.copy_(v)
    env._ball_vel_prev[world] = torch.tensor(vel)
    env.sim.forward()


def test_a_rolling_ball_hits_after_touching_the_floor_and_a_velocity_jump_is_a_hit():
    env = DodgeEnv(cpu_config(2, "env.throws.standing_fraction=1.0", "env.reset_yaw=false"), freeze_robot=True)
    _ball_at(env, 0, [0.9, 0.0, 0.1], [-4.0, 0.0, 0.0])  # rolling on the floor into the feet
    _ball_at(env, 1, [0.0, 8.0, 1.5], [0.0, 2.0, 0.0])  # flying far from the robot
    floor = hit0 = False
    for _ in range(30):
        env.step(_zero(env))
        floor |= bool(env.sim.ball_floor[0])
        hit0 |= bool(env.last_hit[0])
        assert not env.last_hit[1]
        if hit0:
            break
    assert floor and hit0  # contact with the floor did not end the ball's live time
    # a contact the list missed shows as a velocity jump with no floor contact
    ix = env.sim.index
    v = env.sim.qvel.clone()
    v[1, ix.ball_qvel.start] += 3.0
    env.sim.qvel.copy_(v)
    env.step(_zero(env))
    assert env.last_hit[1]


def test_depth_below_the_near_plane_reads_far():
    out = normalize_depth(torch.tensor([0.05, 0.1, 2.55, 9.0]), 0.1, 5.0)
    torch.testing.assert_close(out, torch.tensor([1.0, 0.0, 0.5, 1.0]))


# ---------------------------------------------------------------------------- 9 and 10: PPO, learning curves


def test_learning_curve_values_are_ratios_over_the_iteration():
    from pacman_rl.envs.dodge import CURVE_COUNTS
    from pacman_rl.rl.train import learning_curve_values

    steps = [{"curve/resolved": torch.tensor(2.0), "curve/survived": torch.tensor(1.0), "curve/hits": torch.tensor(1.0),
              "curve/falls": torch.tensor(0.0), "curve/throw_steps": torch.tensor(4.0),
              "curve/clearance_sum": torch.tensor(2.0), "curve/barrier_sum": torch.tensor(-1.0), "other": 1.0},
             {"curve/resolved": torch.tensor(2.0), "curve/survived": torch.tensor(2.0), "curve/hits": torch.tensor(0.0),
              "curve/falls": torch.tensor(0.0), "curve/throw_steps": torch.tensor(0.0),
              "curve/clearance_sum": torch.tensor(0.0), "curve/barrier_sum": torch.tensor(0.0)}]
    walking = ({"curve/walk_steps": 3.0, "curve/walk_vx_err": 0.6, "curve/walk_vy_err": 0.3, "curve/walk_wz_err": 0.9},
               {"curve/walk_steps": 1.0, "curve/walk_vx_err": 0.2, "curve/walk_vy_err": 0.1, "curve/walk_wz_err": 0.3})
    for step, walk in zip(steps, walking):
        step.update({k: torch.tensor(v) for k, v in walk.items()})
    out = learning_curve_values(steps)
    # the walking worlds' tracking error: its sums over the walking steps of the iteration
    assert [round(out[f"walking/tracking_error_{a}"], 6) for a in ("vx", "vy", "wz")] == [0.2, 0.1, 0.3]
    assert out["dodge/success_rate"] == 0.75 and out["dodge/throw_hit_rate"] == 0.25
    assert out["dodge/throw_fall_rate"] == 0.0 and out["dodge/throws_resolved"] == 4.0
    assert out["barrier/clearance_during_throws"] == 0.5 and out["barrier/link_cbf_during_throws"] == -0.25
    assert steps[0] == {"other": 1.0} and steps[1] == {}  # raw sums are not logged as per-step means
    none = [{k: torch.tensor(0.0) for k in CURVE_COUNTS}]
    empty = learning_curve_values(none)
    assert math.isnan(empty["dodge/success_rate"]) and math.isnan(empty["walking/tracking_error_vx"])


CELLS = ["none_state", "link_cbf_state", "joint_cbf_state", "none_fixedcam", "link_cbf_fixedcam",
         "joint_cbf_fixedcam", "none_gimbal", "link_cbf_gimbal", "joint_cbf_gimbal"]


@pytest.mark.parametrize("cell", CELLS)
def test_every_cell_trains_and_prints_its_learning_curve(cell, tmp_path, capsys, monkeypatch):
    """A CPU smoke run of each grid cell (8 worlds, 2 iterations): the console (of a wide terminal:
    nothing left out) and ``curve.csv`` carry the learning-curve fields; the std floor and the
    random episode start are in force."""
    from pacman_rl.rl.train import CURVE_FIELDS, train

    monkeypatch.setenv("COLUMNS", "250")
    train(f"{cell}.yaml", [*TINY, "env.num_envs=8", "train.ppo.num_steps_per_env=24", "train.max_iterations=2",
                           "env.throws.interval=[0.2,0.3]"], run_dir=str(tmp_path))
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("iteration ")]
    assert [line.split()[1] for line in lines] == ["1/2", "2/2"]  # one line per iteration
    assert all(re.search(r"style 0\.\d\d  ETA \d+:\d\d \(max_iterations\)$", line) for line in lines)
    assert any(re.search(r"success \S+% hit \S+% fall \S+% of \d+ throws", line) for line in lines)
    rows = list(csv.DictReader(open(tmp_path / "curve.csv")))
    assert [int(r["iteration"]) for r in rows] == [1, 2] and tuple(rows[0]) == CURVE_FIELDS
    assert int(rows[1]["env_steps"]) == 2 * 8 * 24
    assert sum(float(r["throws_resolved"]) for r in rows) > 0
    ckpt = torch.load(tmp_path / "latest.pt", weights_only=False)
    assert ckpt["counters"]["env_steps"] == 2 * 8 * 24


def test_std_floor_and_random_episode_start():
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("none_state.yaml", [*TINY, "env.num_envs=16", "train.amp=false", "train.ppo.num_steps_per_env=2"])
    env = DodgeEnv(cfg)
    rl = rsl_rl_config(cfg, env)
    assert rl["actor"]["distribution_cfg"]["std_range"][0] == 0.05
    runner = PacmanRunner(env, rl, log_dir=None, device="cpu", cfg=cfg)
    with torch.no_grad():
        runner.alg.get_policy().distribution.std_param.fill_(0.01)
    runner.alg.act(env.get_observations())
    assert float(runner.alg.get_policy().output_std.detach().min()) == pytest.approx(0.05)
    runner.learn(1, init_at_random_ep_len=cfg.train.random_episode_start)
    assert env.episode_length_buf.unique().numel() > 4  # worlds no longer in step


def test_a_walk_policy_warm_started_from_a_dodge_export_acts_as_it_does_with_the_ball_parked(tmp_path):
    """train.init_actor: the walk actor (384 inputs) from the published state dodge policy (390):
    the proprioceptive columns copied, the ball terms folded in at the parked ball; then a critic
    warm-up leaves the actor unchanged while the critic learns."""
    from pacman_rl.contract import actor_layout, load_policy
    from pacman_rl.envs.observations import parked_ball_terms
    from pacman_rl.envs.walk import WalkEnv
    from pacman_rl.rl import checkpoint as ckpt
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("walk.yaml", ["device=cpu", "env.num_envs=4", "train.ppo.num_steps_per_env=8",
                                    "train.ppo.critic_warmup_iterations=2", "train.ppo.init_noise_std=0.3"])
    env = WalkEnv(cfg)
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    actor = runner.alg.get_policy()
    inputs = ckpt.warm_start_actor(actor, "policies/link_cbf_state", env.layout, parked_ball_terms(cfg))
    assert inputs == 384
    dodge, _ = load_policy("policies/link_cbf_state/export")
    x = 0.3 * torch.randn(5, 384, generator=torch.Generator().manual_seed(0))
    held = parked_ball_terms(cfg)
    full = torch.cat([x, held["ball_pos_h"].expand(5, 3), held["ball_vel_h"].expand(5, 3)], dim=-1)
    with torch.no_grad():
        assert torch.allclose(actor.as_jit()(x), dodge(full), atol=5e-3)
    before = {k: v.clone() for k, v in actor.state_dict().items() if "normalizer" not in k}
    critic_before = [p.clone() for p in runner.alg.critic.parameters()]
    runner.learn(num_learning_iterations=2)
    after = {k: v for k, v in actor.state_dict().items() if "normalizer" not in k}
    assert all(torch.equal(before[k], after[k]) for k in before)  # the warm-up moved no actor weight
    assert any(not torch.equal(a, b) for a, b in zip(critic_before, runner.alg.critic.parameters()))
    runner.learn(num_learning_iterations=1)  # after it, the policy learns
    assert any(not torch.equal(before[k], v) for k, v in actor.state_dict().items() if k in before)
    with pytest.raises(ValueError, match="train.init_actor .*share no term"):
        gimbal = {"gimbal_angle": actor_layout(4, "gimbal")["gimbal_angle"]}
        ckpt.warm_start_actor(actor, "policies/link_cbf_state", gimbal)
