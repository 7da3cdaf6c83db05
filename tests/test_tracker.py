"""The tracker-aimed gimbal (``env.gimbal_aim=tracker``, ``contract.GimbalTracker``): it keeps the ball
in the gimbal camera's view from the gimbal camera's own noisy estimate, rests at its nominal pitch
without a thrown ball and before each throw, commands on the deploy MuJoCo robot what it commands
in the env for the same estimate, and ``pacman-eval`` / ``pacman-play`` run a gimbal policy with it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import LinearPolicy, cpu_config

from pacman_rl import cli
from pacman_rl.config import ConfigError, load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.estimator import BallEstimate, CameraModel, in_view
from pacman_rl.eval.gimbal import measure_aim

TRACKER = ("env.perception=gimbal", "env.gimbal_aim=tracker", "env.reset_yaw=false", "env.reset_joint_noise=0",
           "env.reference_init=0", "env.home.fraction=0", "env.camera.randomize=false")


def _gimbal_export(path, aim: str = "oracle"):
    path.mkdir(parents=True, exist_ok=True)
    cfg = load_config("base.yaml", ["env.perception=gimbal", f"env.gimbal_aim={aim}"])
    layout = actor_layout(4, "gimbal")
    dim = max(s.stop for s in layout.values())
    torch.jit.script(LinearPolicy(dim, 0.0)).save(str(path / "policy.pt"))
    (path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    return path


def test_the_tracker_keeps_the_ball_in_view_from_first_sight_to_arrival():
    """16 seeded reset throws at the statue (its gimbal alone moves): the tracker, aiming from the
    estimate of the gimbal camera's own noisy 64 × 36 depth, keeps the ball in view on ≥ 90 % of
    the control steps from first sight to arrival. The oracle (the true ball) does about as well;
    a gimbal held at its nominal pitch does worse, so the figure measures the aim."""
    tracker, oracle = measure_aim("tracker", 16, seed=0), measure_aim("oracle", 16, seed=0)
    nominal = measure_aim("tracker", 16, seed=0, overrides=["env.tracker.max_rate=1e-6"])
    for r in (tracker, oracle, nominal):
        print(r.summary())
    assert tracker.seen == 16 and tracker.share >= 0.90
    assert oracle.share >= 0.90 and abs(tracker.share - oracle.share) < 0.03
    assert nominal.share < tracker.share - 0.03 and nominal.pitch_range_deg == pytest.approx((0.0, 0.0), abs=0.05)
    assert tracker.pitch_range_deg[0] < -20.0  # it follows the ball down to its limit (−30°)


def test_in_view_agrees_with_the_rendered_ball():
    """``estimator.in_view`` of the ball's sphere is what the renderer shows: wherever the clean
    64 × 36 render of the gimbal camera has a ball pixel, the sphere reaches into the view (the
    converse fails only where the robot's arm hides it or the ball falls between rays); its centre
    in view implies the sphere in view."""
    n = 6
    env = DodgeEnv(cpu_config(n, *TRACKER, "env.throws.standing_fraction=0", "env.throws.interval=[0.1,0.3]"))
    sim, ix = env.sim, env.sim.index
    camera = CameraModel(64, 36, 54.0)
    rendered = both = 0
    for _ in range(60):
        env.step(torch.zeros(n, 29))
        rot = sim.cam_xmat[:, ix.camera].reshape(-1, 3, 3)
        sphere = in_view(sim.xpos[:, ix.ball_body], sim.cam_xpos[:, ix.camera], rot, camera, sim.ball_radius)
        centre = in_view(sim.xpos[:, ix.ball_body], sim.cam_xpos[:, ix.camera], rot, camera)
        seen = env.ball_source.visible
        assert not (seen & ~sphere).any() and not (centre & ~sphere).any()
        rendered += int(seen.sum())
        both += int((seen == sphere).sum())
    assert rendered > 50 and both > 0.9 * 60 * n


def _set_ball(env, world: int, pos_w, vel_w) -> None:
    """Put ``world``'s ball at ``pos_w`` (3,) moving at ``vel_w`` (3,) (free flight from there)."""
    qpos, qvel = env.sim.qpos.clone(), env.sim.qvel.clone()
    ix = env.sim.index
    qpos[world, ix.ball_qpos.start : ix.ball_qpos.start + 3] = torch.as_tensor(pos_w)
    qvel[world, ix.ball_qvel] = torch.cat([torch.as_tensor(vel_w), torch.zeros(3)])
    env.sim.write_state(torch.arange(env.num_envs) == world, qpos, qvel)
    env.sim.forward()


def test_without_a_thrown_ball_the_gimbal_stays_at_its_nominal_pitch():
    """Ball-free worlds (the ball parked beside the robot): the command is exactly 0 and the
    gimbal stays there. A ball flying away through the view, then lying on the floor, is tracked
    (a valid estimate) and not followed. A ball coming at the robot is."""
    n = 2
    env = DodgeEnv(cpu_config(n, *TRACKER, "env.throws.standing_fraction=1"), freeze_robot=True)
    tracker = env.perception.tracker
    mount = env.sim.xpos[1, env.perception._torso] + torch.tensor([0.08, 0.0, 0.45])
    valid = 0
    for step in range(60):
        if step == 5:  # world 1: tossed away from the robot, 0.6 m ahead of the camera
            _set_ball(env, 1, mount + torch.tensor([0.6, 0.1, 0.1]), torch.tensor([3.0, 0.3, 2.5]))
        env.step(torch.zeros(n, 29))
        valid += int(env.ball_source.estimate.valid[1])
        assert (tracker.pitch == 0).all() and (env.sim.target[:, -1] == 0).all()
        assert env.perception.gimbal_angle().abs().max() < 1e-4
    assert valid >= 15 and not env.ball_source.estimate.valid[0]  # the receding ball was tracked
    _set_ball(env, 1, mount + torch.tensor([3.0, 0.2, 0.7]), torch.tensor([-5.0, -0.3, -3.0]))  # at the robot
    for _ in range(20):
        env.step(torch.zeros(n, 29))
    assert tracker.pitch[0] == 0 and tracker.pitch.min() < math.radians(-10.0)


def test_each_throw_starts_at_the_nominal_pitch():
    """Two throws per world, the second 0.4 s after the first's flight (0.8 s live) ends: at each
    launch the tracker's command is 0 and the gimbal is at its nominal pitch, though it followed
    the first ball down (hold, then back at the rate limit)."""
    n = 3
    env = DodgeEnv(cpu_config(n, *TRACKER, "env.throws.max_flight=0.8"),
                   freeze_robot=True)  # the statue: only the gimbal moves
    env.terminate_on_hit = False  # both throws in one episode
    throws = seeded_throws(2 * n, 5)
    env.set_throw_schedule(throws.index(torch.arange(2 * n).reshape(n, 2)), torch.tensor([[0.2, 0.4]] * n))
    env.reset_all()
    tracker, launches, followed = env.perception.tracker, 0, 0.0
    for _ in range(int((0.2 + 0.8 + 0.4) / env.dt) + 5):
        fired_before = env.launcher.throws_fired.clone()
        env.step(torch.zeros(n, 29))
        command = tracker.pitch  # this step's command, made before the launch in it
        angle = env.perception.gimbal_angle()[:, 0]  # the gimbal as the ball leaves the hand
        fired = env.launcher.throws_fired > fired_before
        assert (command[fired] == 0).all() and (angle[fired].abs() < 1e-3).all()
        launches += int(fired.sum())
        followed = max(followed, float(tracker.pitch.abs().max()))
    assert launches == 2 * n and followed > math.radians(10.0)


def _estimates(steps: int) -> list[BallEstimate]:
    """A made-up estimate sequence: a ball closing on the robot from 3 m (valid from the 3rd frame),
    lost for 15 frames (hold, then back to nominal), then one moving away (not followed)."""
    out = []
    for k in range(steps):
        t = k * 0.02
        if k < 25:
            pos = torch.tensor([3.0 - 5.0 * t, 0.2, 2.0 - 3.0 * t])
            vel = torch.tensor([-5.0, 0.0, -3.0])
            valid = k >= 2
        elif k < 40:
            pos, vel, valid = torch.tensor([0.5, 0.0, 0.2]), torch.zeros(3), False
        else:
            pos, vel, valid = torch.tensor([1.0 + 4.0 * (t - 0.8), 0.0, 1.8]), torch.tensor([4.0, 0.0, 0.0]), True
        out.append(BallEstimate(pos.view(1, 3), vel.view(1, 3), torch.eye(6).unsqueeze(0),
                                torch.tensor([valid]), torch.tensor([valid])))
    return out


def test_the_deploy_robots_gimbal_and_the_envs_command_the_same_pitch():
    """The same estimates, step by step, to the env's gimbal (``Perception.aim``) and to the deploy
    MuJoCo robot's (``MujocoBackend.aim_gimbal``), both robots in the default stand: the same
    command to 1e-6 rad at every step, through following (rate-limited at 7.2° a step), holding,
    returning to nominal and ignoring a receding ball."""
    from pacman_rl.deploy.mujoco_backend import MujocoBackend

    env = DodgeEnv(cpu_config(1, *TRACKER, "env.throws.standing_fraction=1"))
    robot = MujocoBackend(gimbal=True, gimbal_aim="tracker")
    ctrl = env.sim.target.clone()
    env_cmd, robot_cmd, followed = [], [], []
    for est in _estimates(55):
        env.perception.aim(None, None, ctrl, est)
        env_cmd.append(float(ctrl[0, -1]))
        robot_cmd.append(robot.aim_gimbal(est))
        assert robot.data.ctrl[robot.model.nu - 1] == robot_cmd[-1]
        assert bool(robot.tracker.following[0]) == bool(env.perception.tracker.following[0])
        followed.append(bool(env.perception.tracker.following[0]))
    env_cmd, robot_cmd = np.array(env_cmd), np.array(robot_cmd)
    np.testing.assert_allclose(env_cmd, robot_cmd, atol=1e-6)
    step = np.diff(env_cmd)
    last = max(k for k in range(25) if followed[k])  # the closing ball, followed until it nears the robot
    assert env_cmd[:2].tolist() == [0.0, 0.0] and not any(followed[:2]) and last > 15
    assert env_cmd[:last + 1].min() < -0.3  # it followed the ball down
    assert np.isclose(np.abs(step).max(), math.radians(360.0) * 0.02, atol=1e-6)  # the rate limit binds
    hold = round(0.2 / 0.02)
    assert np.all(env_cmd[last + 1 : last + 1 + hold] == env_cmd[last])  # held 0.2 s without a track
    back = env_cmd[last + hold:]
    assert back[1] != back[0] and np.all(np.diff(back) >= 0) and back[6] == 0.0  # then back to nominal
    assert not any(followed[40:]) and np.all(env_cmd[40:] == 0.0)  # the receding ball is not followed


def test_pacman_eval_and_play_run_a_gimbal_policy_with_the_tracker(tmp_path, monkeypatch, capsys):
    """``pacman-eval --policy <gimbal policy> --gimbal-aim tracker`` runs and ``result.json`` records
    the aim; ``pacman-play`` of a gimbal policy with the tracker never calls the oracle, and its
    gimbal follows a throw; asking a state policy for the tracker is one line."""
    from pacman_rl.deploy import mujoco_backend
    from pacman_rl.deploy.loop import DeployLoop

    export = _gimbal_export(tmp_path / "gimbal")
    cli.eval_main(["--policy", str(export), "--gimbal-aim", "tracker", "--throws", "2", "--device", "cpu",
                   "--out", str(tmp_path / "eval")])
    saved = json.loads((tmp_path / "eval" / "result.json").read_text())
    assert saved["gimbal_aim"] == "tracker" and saved["perception"] == "gimbal"
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("success ")
    tracked = _gimbal_export(tmp_path / "tracked", aim="tracker")  # trained with the tracker: its default
    cli.eval_main(["--policy", str(tracked), "--throws", "1", "--device", "cpu", "--out", str(tmp_path / "e2")])
    assert json.loads((tmp_path / "e2" / "result.json").read_text())["gimbal_aim"] == "tracker"

    def no_oracle(*args, **kwargs):
        raise AssertionError("the oracle aimed the gimbal")

    monkeypatch.setattr(mujoco_backend, "gimbal_target", no_oracle)
    cli.play_main(["--policy", str(export), "--gimbal-aim", "tracker", "--seconds", "1.6", "--throws", "1",
                   "--every", "0.5", "--no-realtime"])
    assert "throws 1" in capsys.readouterr().out
    robot = mujoco_backend.MujocoBackend(gimbal=True, gimbal_aim="tracker")
    loop = DeployLoop(str(export), robot, realtime=False)
    angles = []
    throws = seeded_throws(1, 0)
    for k in range(60):
        if k == 10:
            robot.throw(throws, 0)
        loop.step()
        angles.append(robot.gimbal_angle())
    assert max(abs(a) for a in angles[:10]) < 1e-4 and max(abs(a) for a in angles) > math.radians(5.0)
    state = tmp_path / "state"
    state.mkdir()
    cfg = load_config("base.yaml")
    layout = actor_layout(4, "state")
    torch.jit.script(LinearPolicy(390, 0.0)).save(str(state / "policy.pt"))
    (state / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, 390, 0)))
    for main in (cli.eval_main, cli.play_main):
        with pytest.raises(SystemExit) as exit_:
            main(["--policy", str(state), "--gimbal-aim", "tracker", "--throws", "1", *(
                ["--device", "cpu"] if main is cli.eval_main else ["--seconds", "0.1"])])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "points a gimbal" in err[0] and "state policy has none" in err[0]


@pytest.mark.parametrize("override, words", [
    ("env.gimbal_aim=tracker", "env.gimbal_aim = tracker is for a gimbal policy"),
    ("env.tracker.max_rate=0", "env.tracker.max_rate = 0.0 must be > 0"),
])
def test_config_refuses_a_tracker_without_a_gimbal(override, words):
    with pytest.raises(ConfigError, match=words):
        load_config("link_cbf_state.yaml", [override])
    assert load_config("link_cbf_gimbal.yaml", ["env.gimbal_aim=tracker"]).env.gimbal_aim == "tracker"
