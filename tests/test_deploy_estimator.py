"""The deploy loop with ``--ball-source estimator``: a state-oracle policy fed by the robot's own
camera through ``estimator.py`` on the CPU MuJoCo robot and on the G1 (dry run), and the one-line
refusals (no camera, a camera without a mask, no ball source at all)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import LinearPolicy, run_cli

from pacman_rl.config import load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.deploy.ball_source import CameraPose
from pacman_rl.deploy.loop import DeployLoop
from pacman_rl.deploy.mujoco_backend import MujocoBackend
from pacman_rl.deploy.unitree import G1LowLevel
from pacman_rl.envs.launcher import seeded_throws


def _export(path, perception: str, scale: float = 0.0):
    path.mkdir(parents=True, exist_ok=True)
    cfg = load_config("base.yaml", [f"env.perception={perception}"])
    layout = actor_layout(4, perception)
    dim = max(s.stop for s in layout.values())
    torch.jit.script(LinearPolicy(dim, scale)).save(str(path / "policy.pt"))
    (path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    return path


@pytest.fixture(scope="module")
def state_export(tmp_path_factory):
    out = _export(tmp_path_factory.mktemp("state"), "state")
    yield out
    shutil.rmtree(out, ignore_errors=True)  # module-scoped: pytest's retention policy keeps it otherwise


def test_camera_pose_from_the_robot_state_is_the_simulators():
    """Forward kinematics of the measured joints and the IMU attitude, the pelvis's xy from the
    pose source and its height from the stance foot: the camera's pose the simulator computes, to
    1 cm and 0.01 rad, standing and in a lean."""
    import mujoco

    backend = MujocoBackend()
    pose = CameraPose()
    m, d, ix = backend.model, backend.data, backend.index
    for lean in (0.0, 0.25):
        d.qpos[ix.joint_qpos[12]] = lean  # waist yaw
        d.qpos[ix.joint_qpos[14]] = lean  # waist pitch
        mujoco.mj_forward(m, d)
        foot_z = min(d.xpos[f, 2] for f in pose.kinematics.feet)
        d.qpos[2] += pose.foot_height - foot_z  # the stance foot on the floor, as the robot stands
        mujoco.mj_forward(m, d)
        state = backend.read_state()
        cam_pos, cam_rot, pelvis = pose(state, d.qpos[:2])
        assert np.abs(cam_pos - d.cam_xpos[ix.camera]).max() < 0.01
        assert np.abs(cam_rot - d.cam_xmat[ix.camera].reshape(3, 3)).max() < 0.01
        assert abs(pelvis[2] - d.qpos[2]) < 0.01


def test_state_policy_on_the_mujoco_robot_reads_the_estimate(state_export):
    """A state policy with --ball-source estimator on the CPU MuJoCo robot: its ball terms are the
    estimator's, which follow the simulator's ball (heading frame, relative to the pelvis) to
    ≤ 5 cm RMS while the track is valid (the simulated camera is clean); the track is valid within
    100 ms of the ball's first frame and not before the throw."""
    backend = MujocoBackend()
    loop = DeployLoop(state_export, backend, realtime=False, ball_source="estimator")
    layout = loop.meta["layout"]
    pos_slot = slice(layout["ball_pos_h"]["start"], layout["ball_pos_h"]["start"] + 3)
    vel_slot = slice(layout["ball_vel_h"]["start"], layout["ball_vel_h"]["start"] + 3)
    throws = seeded_throws(1, seed=5)
    errors, valid, seen, hit = [], [], [], False
    for k in range(75):
        if k == 25:
            backend.throw(throws, 0)
        truth = backend.ball_state()  # at the instant the step reads the camera (the step then simulates)
        loop.step()
        est = loop.estimator.estimate
        obs = loop.stats.observations[-1]
        hit |= backend.events()["hit"]  # after a contact the ball is deflected: not the throw
        ok = bool(est.valid[0])
        valid.append(ok)
        seen.append(bool(loop.estimator.estimator.measurement.present))
        if ok:
            np.testing.assert_allclose(obs[pos_slot], loop.estimator.estimate_h[0], atol=1e-5)
            np.testing.assert_allclose(obs[vel_slot], loop.estimator.estimate_h[1], atol=1e-5)
            if truth.live and not hit:
                errors.append(np.linalg.norm(obs[pos_slot] - truth.pos_h))
    assert not any(valid[:25])
    first = seen.index(True)
    assert any(valid[first : first + 6])
    rms = float(np.sqrt(np.mean(np.square(errors))))
    print(f"{len(errors)} valid frames in flight, position rms {rms:.3f} m")
    assert len(errors) > 10 and rms < 0.05


def test_pacman_play_dry_run_on_the_g1_with_the_estimator(state_export, capsys):
    """``pacman-play --backend unitree --dry-run`` runs a state export with --ball-source estimator
    (the simulated G1's head camera through the estimator); without it the one-line refusal stays."""
    def play(*extra):
        return run_cli(capsys, "play", "--policy", state_export, "--backend", "unitree", "--dry-run", "--seconds", "2",
                       "--throws", "1", "--no-realtime", *extra)

    ok = play("--ball-source", "estimator")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert ok.stdout.strip().splitlines()[-1].startswith("100 steps")
    refused = play()
    assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1
    assert "a state-oracle policy needs a ball-state source on the G1: use --ball-source estimator" in refused.stderr
    assert "Traceback" not in refused.stderr


def test_bad_input_is_one_line(state_export, tmp_path, capsys):
    """No camera, a camera without a mask, a mask of the wrong size, a camera policy given the
    estimator: one ``ValueError`` line each; through ``pacman-play``: exit 2, no traceback."""
    meta = json.loads((state_export / "policy.json").read_text())
    with pytest.raises(ValueError, match=r"^a state-oracle policy with --ball-source estimator needs a depth camera "
                                         r"with a ball mask on the G1: give the backend a depth camera"):
        DeployLoop(state_export, G1LowLevel(meta, dry_run=True), ball_source="estimator")
    no_mask = G1LowLevel(meta, dry_run=True, camera=lambda: (np.ones((36, 64)), None))
    with pytest.raises(ValueError, match=r"^the camera of the G1 gives no ball mask"):
        DeployLoop(state_export, no_mask, ball_source="estimator")
    depth_only = G1LowLevel(meta, dry_run=True, camera=lambda: np.ones((36, 64)))
    with pytest.raises(ValueError, match=r"^the camera of the G1 gives no ball mask"):
        DeployLoop(state_export, depth_only, ball_source="estimator")
    wrong = G1LowLevel(meta, dry_run=True, camera=lambda: (np.ones((36, 64)), np.zeros((9, 16), bool)))
    with pytest.raises(ValueError, match=r"^the camera of the G1 gives a \(9, 16\) mask for a \(36, 64\) depth image"):
        DeployLoop(state_export, wrong, ball_source="estimator")
    camera_policy = _export(tmp_path / "cam", "fixed_camera")
    with pytest.raises(ValueError, match=r"^--ball-source estimator feeds a state-oracle policy's ball terms"):
        DeployLoop(camera_policy, MujocoBackend(), ball_source="estimator")
    proc = run_cli(capsys, "play", "--policy", camera_policy, "--seconds", "1", "--ball-source", "estimator")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


# ---------------------------------------------------------------------------- the +filter on the robot


def test_the_robots_filter_is_the_benchmarks_projection():
    """``JointFilter`` (the robot's +filter: CPU MuJoCo posed from the measured state, the ball
    relative to the pelvis in its heading frame) gives the target the training code's
    ``barriers.joint_cbf`` gives on the simulator's own world-frame state (pelvis at rest, so the
    ball's relative and world velocities agree), to 1e-6 rad; it acts on an incoming ball."""
    import mujoco

    from pacman_rl.config import BarrierCfg
    from pacman_rl.deploy.joint_filter import JointFilter
    from pacman_rl.envs import barriers as B
    from pacman_rl.robot import g1

    backend = MujocoBackend()
    m, d, ix = backend.model, backend.data, backend.index
    filt = JointFilter(backend.control_dt)
    table = B.LinkTable.from_model(m, ix, dtype=torch.float64)
    c = BarrierCfg()
    acted = 0
    backend.throw(seeded_throws(1, seed=2), 0)
    for k in range(25):
        q_target = g1.DEFAULT_JOINT_POS + 0.2 * np.sin(0.3 * k + np.arange(29))
        d.qvel[0:3] = 0.0  # the pelvis at rest: the two conventions for the ball's velocity agree
        mujoco.mj_forward(m, d)
        state, ball = backend.read_state(), backend.ball_state()
        robot = filt(state, q_target, ball)
        frames = B.frames_from_mjdata(d, ix.root_body)
        pos, vel = B.link_points(table, frames)
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64)).unsqueeze(0)  # noqa: E731
        b, v = ix.ball_qpos.start, ix.ball_qvel.start
        ball_pos, ball_vel = t(d.qpos[b : b + 3]), t(d.qvel[v : v + 3])
        gate = B.threat_gate(torch.tensor([ball.live]), ball_vel, c.min_ball_speed, ball_pos - t(d.qpos[:3]),
                             c.sensing_range)
        world = B.joint_cbf(table, frames, pos, vel, ball_pos, ball_vel, torch.tensor([0.1], dtype=torch.float64), gate,
                            t(state.q), t(q_target), backend.control_dt, alpha=c.joint_alpha, d_buf=c.buffer,
                            delta_max=c.urgency_max, t_alert=c.urgency_time, d_safe=c.safe_distance)
        np.testing.assert_allclose(robot, world.target[0].numpy(), atol=1e-6)
        acted += bool(filt.last.acting[0])
        backend.send_targets(q_target)
    assert acted > 5


def test_filter_on_the_deploy_loop_with_the_estimate(state_export, tmp_path, capsys):
    """``--filter --ball-source estimator`` on the MuJoCo robot: the sent targets are the projection
    of the policy's (it acts while the ball comes), a camera policy may use it too; on the G1 dry
    run it runs, and without a ball source the +filter is refused in one line."""
    from pacman_rl.robot import g1

    loop = DeployLoop(state_export, MujocoBackend(), realtime=False, ball_source="estimator", barrier_filter=True)
    stats = loop.run(2.0, seeded_throws(1, seed=2), throw_times=[0.5])
    assert stats.filter_acting > 3 and "filter acting on" in stats.summary()
    moved = [np.abs(t - g1.DEFAULT_JOINT_POS).max() for t in stats.targets]  # a zero policy's own target: default
    assert max(moved) > 1e-3 and moved[0] < 1e-9
    cam = _export(tmp_path / "cam", "fixed_camera")
    DeployLoop(cam, MujocoBackend(), realtime=False, ball_source="estimator", barrier_filter=True).run(0.2)
    meta = json.loads((cam / "policy.json").read_text())
    backend = G1LowLevel(meta, dry_run=True, camera=lambda: (np.ones((36, 64)), np.zeros((36, 64), bool)))
    with pytest.raises(ValueError,
                       match=r"^the \+filter needs a ball-state source on the G1: use --ball-source estimator"):
        DeployLoop(cam, backend, barrier_filter=True)
    ok = run_cli(capsys, "play", "--policy", state_export, "--backend", "unitree", "--dry-run", "--seconds", "2",
                 "--throws", "1", "--no-realtime", "--ball-source", "estimator", "--filter")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "filter acting on" in ok.stdout


def test_play_recording_shows_the_true_and_the_estimated_ball(state_export, tmp_path):
    """``pacman-play --record`` with the estimator: the recording is written and the loop kept, for
    every step, the truth read at the camera's instant beside the estimate it logged."""
    from pacman_rl.viz.record import LoopRecorder, covariance_ellipsoid

    rec = tmp_path / "play.rrd"
    loop = DeployLoop(state_export, MujocoBackend(), realtime=False, ball_source="estimator",
                      recorder=LoopRecorder(rec))
    loop.run(1.2, seeded_throws(1, seed=4), throw_times=[0.3])
    assert rec.stat().st_size > 0 and loop.true_ball is not None
    half, quat = covariance_ellipsoid(np.diag([4.0, 1.0, 0.25]))
    assert sorted(np.round(half, 6).tolist()) == [1.0, 2.0, 4.0] and abs(np.linalg.norm(quat) - 1) < 1e-9
