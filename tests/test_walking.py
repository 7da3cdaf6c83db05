"""Dodging while walking: the walking regime's seeded plan, throws that lead a walking robot, the
walking-dodge worlds' rewards, and the deploy loop with one policy that walks on a command."""

from __future__ import annotations

import numpy as np
import torch
from conftest import cpu_config

from pacman_rl.config import WalkCfg, load_config
from pacman_rl.envs.dodge import TRIAL_STEPS, DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.eval.walking import (
    COMMAND_HOLD_S,
    FIRST_THROW_S,
    WALK_BEFORE_THROW_S,
    walking_plan,
    walking_record,
)
from pacman_rl.rotations import rotate_inverse

DT = 0.02


def test_walking_plan_commands_and_throw_moments_are_seeded():
    """The same seed gives the same commands, hold times, throw moments and throws (and
    ``throws.json``); another seed others. Commands lie in the walk env's ranges, a share of them
    zero; each throw leaves its trial window and the walk before the next throw inside its slot."""
    steps, rounds = 1000, 4
    a = walking_plan(16, steps, rounds, 3, WalkCfg(), DT)
    b = walking_plan(16, steps, rounds, 3, WalkCfg(), DT)
    c = walking_plan(16, steps, rounds, 4, WalkCfg(), DT)
    for x, y in ((a.commands, b.commands), (a.command_steps, b.command_steps), (a.throw_steps, b.throw_steps),
                 (a.throws.launch_pos, b.throws.launch_pos)):
        assert torch.equal(x, y)
    assert not torch.equal(a.commands, c.commands) and not torch.equal(a.throw_steps, c.throw_steps)
    assert walking_record(16, rounds, steps * DT, 3) == walking_record(16, rounds, steps * DT, 3)
    cfg = WalkCfg()
    lo = torch.tensor([cfg.lin_vel_x[0], cfg.lin_vel_y[0], cfg.ang_vel_z[0]])
    hi = torch.tensor([cfg.lin_vel_x[1], cfg.lin_vel_y[1], cfg.ang_vel_z[1]])
    assert ((a.commands >= lo) & (a.commands <= hi)).all()
    still = (a.commands == 0).all(-1).float().mean()
    assert 0.05 < still < 0.3  # still_fraction 0.15
    holds = a.command_steps.diff(dim=-1) * DT
    assert holds.min() >= COMMAND_HOLD_S[0] - DT and holds.max() <= COMMAND_HOLD_S[1] + DT
    t = a.throw_steps
    assert (t[:, 0] * DT >= FIRST_THROW_S).all() and (t[:, -1] + TRIAL_STEPS < steps).all()
    assert (t.diff(dim=-1) >= TRIAL_STEPS + round(WALK_BEFORE_THROW_S / DT)).all()
    assert a.throws.up[:, 0].all() and not a.throws.up[:, 1].any()  # UP and DOWN alternate
    assert torch.equal(a.command_at(0), a.commands[:, 0])


def test_a_throw_at_a_walking_robot_arrives_where_the_robot_will_be():
    """``env.launch(lead=True)``: aimed at the base's position after the flight at its current
    velocity; the ball passes within 2 cm of that point at the planned time (the robot here held
    at its stand: the aim is tested, not a dodge)."""
    env = DodgeEnv(cpu_config(2, "env.throws.standing_fraction=1.0", "env.reference_init=0.0",
                              "env.reset_yaw=false"), freeze_robot=True)
    velocity = torch.tensor([[2.0, 1.0, 0.0], [1.5, -1.5, 0.0]])  # fast: the aim point well clear of the frozen robot
    env.sim.qvel[:, 0:3] = velocity  # what the launch reads of a robot walking at this velocity
    throws = seeded_throws(2, 5)
    start = env._state()["pelvis_pos_w"][:, :2].clone()
    env.launch(torch.ones(2, dtype=torch.bool), throws, lead=True)
    # heading 0: the aim point (its noise included) moved on by the velocity over the flight
    lead = velocity[:, :2] * throws.flight_time.unsqueeze(-1)
    expected = torch.cat([start + throws.aim[:, :2] + lead, throws.aim[:, 2:]], -1)
    assert torch.allclose(env.launcher.aim_w, expected, atol=1e-5)
    zero = torch.zeros(2, env.num_actions)
    path = [env._state()["ball_pos_w"].clone()]
    for _ in range(int(0.7 / env.dt)):
        env.step(zero)
        path.append(env._state()["ball_pos_w"].clone())
    path = torch.stack(path)  # (T, 2, 3) at control steps
    k = (throws.flight_time / env.dt).floor().long()
    u = (throws.flight_time / env.dt - k).unsqueeze(-1)
    w = torch.arange(2)
    at_arrival = (1 - u) * path[k, w] + u * path[k + 1, w]  # between the control steps around the arrival
    assert ((at_arrival - expected).norm(dim=-1) < 0.02).all(), (at_arrival, expected)


def test_walking_worlds_track_outside_trials_and_dodge_inside_them():
    """env.walking: every thrown-at world walks on a random command (the observation's), the
    station rows are off there, tracking is rewarded outside the trial windows and the dodge
    terms inside them."""
    env = DodgeEnv(cpu_config(4, "env.walking.fraction=1.0", "env.throws.standing_fraction=0.0",
                              "env.throws.interval=[0.5,0.6]", "env.reference_init=0.0",
                              "env.walk.still_fraction=0.0"), freeze_robot=True)
    assert env.walking_world.all() and not env.home_world.any()
    assert {"walk_track_lin_vel", "walk_track_ang_vel"} <= set(env._reward_terms)
    st = env._state()
    throw = torch.zeros(4, dtype=torch.bool)
    terms = {name: term for name, (_, term) in env._reward_terms.items()}
    s = dict(st, throw=throw, fall=torch.zeros(4, dtype=torch.bool))
    for name in ("station_hold", "stillness_when_safe", "action_rate_when_safe"):
        if name in terms:
            assert (terms[name](s) == 0).all(), name
    assert torch.equal(env.commands, env.random_command) and (env.commands.abs().sum(-1) > 0).all()
    env.trial_open[:] = torch.tensor([True, False, True, False])
    tracking = terms["walk_track_lin_vel"](s)
    assert (tracking[[0, 2]] == 0).all() and (tracking[[1, 3]] > 0).all()
    core = terms["distance_to_core"](s)
    assert (core[[0, 2]] > 0).all() and (core[[1, 3]] == 0).all()
    # the learning curve's tracking error: the walking worlds outside their trials, |v - command|
    from pacman_rl.rl.console import learning_curve_values

    command = env.commands.clone()
    _, _, _, extras = env.step(torch.zeros(4, env.num_actions))
    st = env._state()
    vel = torch.cat([rotate_inverse(st["quat"], st["base_lin_vel_w"])[:, :2], st["base_ang_vel_b"][:, 2:]], -1)
    expected = (vel - command).abs()[[1, 3]].mean(0)
    log = dict(extras["log"])
    assert float(log["curve/walk_steps"]) == 2
    rates = learning_curve_values([log])
    got = [rates[f"walking/tracking_error_{a}"] for a in ("vx", "vy", "wz")]
    assert torch.allclose(torch.tensor(got), expected, atol=1e-5), (got, expected)
    assert expected[0] > 0.05 or expected[2] > 0.05  # a frozen robot does not track a moving command
    assert load_config("link_cbf_state_walking.yaml").env.walking.fraction > 0


def test_one_policy_deploy_loop_walks_on_its_command_and_never_switches(monkeypatch):
    """``DeployLoop(commands=...)`` with no walk policy: each observation carries the command, the
    policy acts alone at every step, and the switch is never consulted."""
    from pacman_rl.contract import actor_layout
    from pacman_rl.deploy.loop import DeployLoop, constant_command
    from pacman_rl.deploy.mujoco_backend import MujocoBackend
    from pacman_rl.switch import ModeSwitch

    calls = []
    monkeypatch.setattr(ModeSwitch, "update", lambda self, *a, **k: calls.append(1))
    backend = MujocoBackend()
    loop = DeployLoop("policies/link_cbf_state/export", backend, realtime=False,
                      commands=constant_command(0.4, 0.0, 0.0))
    start = backend.data.qpos[:2].copy()
    stats = loop.run(3.0)
    assert not calls and stats.switches == 0 and set(stats.modes) == {"dodge"} and set(stats.blend) == {1.0}
    command = actor_layout(4, "state")["command"]
    newest = np.stack(stats.observations)[:, command.start + 3 * 3: command.stop]  # the newest frame's command
    assert np.allclose(newest, [0.4, 0.0, 0.0])
    moved = backend.data.qpos[:2] - start
    print("moved", moved)
    assert moved[0] > 0.1 and moved[0] > abs(moved[1])  # the state policy walks forward on it (its walk-home worlds)


def test_pacman_play_takes_a_command_for_one_policy_and_refuses_it_beside_a_walk_policy(capsys):
    import pytest

    from pacman_rl import cli

    base = ["--policy", "policies/link_cbf_state/export", "--seconds", "0.2", "--throws", "0", "--no-realtime"]
    cli.play_main([*base, "--command", "0.3,0,0"])
    assert "mode switches 0" in capsys.readouterr().out
    for extra, message in ((["--command", "fast"], "--command 'fast': expected goto or VX,VY,WZ"),
                           (["--command", "goto", "--walk-policy", "results/walk_cpu/export"],
                            "--command is for one policy that walks and dodges")):
        with pytest.raises(SystemExit) as exit_:
            cli.play_main([*base, *extra])
        assert exit_.value.code == 2 and message in capsys.readouterr().err
