"""The robot side's contract: backend capabilities checked at start, pose sources, one walk ↔ dodge
switch for the benchmark and the deploy loop, no simulator on the robot, and the G1 command path
fed by a simulated robot with the SDK replaced at its import boundary."""

from __future__ import annotations

import shutil
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
from conftest import run_cli

from pacman_rl import PROJECT_ROOT
from pacman_rl.deploy.backend import BALL_STATE, BASE_POSE, ROBOT_STATE, BallState, RobotBackend, RobotState
from pacman_rl.deploy.loop import DeployLoop
from pacman_rl.deploy.mujoco_backend import MujocoBackend
from pacman_rl.deploy.pose import LegOdometry
from pacman_rl.deploy.unitree import HG_MOTOR_SLOTS, G1LowLevel, LowCmd, MotorCmd, default_joint_range
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.rl.train import train
from pacman_rl.robot import g1
from pacman_rl.switch import DODGE, WALK, ModeSwitch

TINY = ["device=cpu", "env.num_envs=2", "train.ppo.num_steps_per_env=2", "train.max_iterations=1", "train.amp=false"]


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Trained-shape exports (512-256-128 actors, one tiny iteration) of a fixed-camera, a state, a
    gimbal cell and the walk policy. The networks start from torch's global generator: seeded here,
    so the exports do not depend on which tests ran before."""
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("exports")
    for name in ("link_cbf_fixedcam", "link_cbf_state", "link_cbf_gimbal", "walk"):
        train(f"{name}.yaml", TINY, run_dir=str(out / name))
    yield {name: out / name / "export" for name in ("link_cbf_fixedcam", "link_cbf_state", "link_cbf_gimbal", "walk")}
    shutil.rmtree(out, ignore_errors=True)  # module-scoped: pytest's retention policy keeps it otherwise


# ---------------------------------------------------------------------------- capabilities


def test_the_loop_names_what_a_backend_lacks(exports):
    import json

    g1_dry = G1LowLevel(json.loads((exports["link_cbf_state"] / "policy.json").read_text()), dry_run=True)
    with pytest.raises(ValueError, match=r"^a state-oracle policy needs a ball-state source on the G1: "
                                         r"use --ball-source estimator \(the head camera's depth and ball mask "
                                         r"through estimator.py\), a camera policy, or give the backend an "
                                         r"external ball tracker \(ball_source\)$"):
        DeployLoop(exports["link_cbf_state"], g1_dry)
    with pytest.raises(ValueError,
                       match="a gimbal policy needs the gimbal's angle on the G1: use a fixed-camera policy"):
        DeployLoop(exports["link_cbf_gimbal"], G1LowLevel(g1_dry_meta(exports), dry_run=True,
                                                          camera=lambda: (np.ones((36, 64)), np.zeros((36, 64), bool))))
    with pytest.raises(ValueError, match="needs a depth camera with a ball mask on the G1"):
        DeployLoop(exports["link_cbf_fixedcam"], G1LowLevel(g1_dry_meta(exports), dry_run=True))


def g1_dry_meta(exports):
    import json

    return json.loads((exports["link_cbf_fixedcam"] / "policy.json").read_text())


def test_pacman_play_dry_run_on_the_g1(exports, capsys):
    def _play(*args):
        return run_cli(capsys, "play", *args)

    ok = _play("--policy", str(exports["link_cbf_fixedcam"]), "--walk-policy", str(exports["walk"]), "--backend",
               "unitree", "--dry-run", "--seconds", "3", "--throws", "1", "--no-realtime")
    assert ok.returncode == 0, ok.stderr[-2000:]
    summary = ok.stdout.strip().splitlines()[-1]
    assert summary.startswith("150 steps") and "throws 1" in summary, summary
    state = _play("--policy", str(exports["link_cbf_state"]), "--backend", "unitree", "--dry-run", "--seconds", "1")
    assert state.returncode == 2 and len(state.stderr.strip().splitlines()) == 1
    assert "a state-oracle policy needs a ball-state source on the G1" in state.stderr


# ---------------------------------------------------------------------------- pose


@pytest.mark.parametrize("clip", ["sidestep_left", "step_back"])
def test_leg_odometry_follows_a_stepping_clip(clip):
    """The clips' stance feet stay put (< 0.02 mm), as a walking robot's do: over 5 s of stepping
    the odometry stays within 0.1 m and 0.1 rad of the clip's true pelvis pose."""
    from pacman_rl.motions.clip import MotionClip

    c = MotionClip.load(PROJECT_ROOT / "motions" / f"{clip}.npz").resample(50.0)
    odo = LegOdometry()
    pos_err = yaw_err = 0.0
    for t in range(250):
        state = RobotState(q=c.joint_pos[t], dq=c.joint_vel[t], quat=c.root_quat[t], gyro=np.zeros(3), stamp=0.02 * t)
        if t == 0:
            odo.reset(state, c.root_pos[0, :2])
        xy, yaw = odo.update(state)
        w, x, y, z = c.root_quat[t]
        true_yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        pos_err = max(pos_err, float(np.linalg.norm(xy - c.root_pos[t, :2])))
        yaw_err = max(yaw_err, abs(yaw - true_yaw))
    travel = float(np.linalg.norm(c.root_pos[249, :2] - c.root_pos[0, :2]))
    print(f"{clip}: travelled {travel:.2f} m, odometry within {pos_err * 100:.2f} cm and {yaw_err:.1e} rad")
    assert travel > 0.3 and pos_err < 0.1 and yaw_err < 0.1


# ---------------------------------------------------------------------------- the switch


class _Replay(RobotBackend):
    """Plays back base poses and ball flags; the robot stands in the default pose."""

    name = "a replay"
    capabilities = frozenset({ROBOT_STATE, BASE_POSE, BALL_STATE})

    def __init__(self, poses, live):
        self.poses, self.live, self.k = poses, live, 0

    def read_state(self):
        yaw = self.poses[self.k][1]
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        return RobotState(q=g1.DEFAULT_JOINT_POS.copy(), dq=np.zeros(29), quat=quat, gyro=np.zeros(3),
                          stamp=0.02 * self.k)

    def base_pose(self):
        return np.array(self.poses[self.k][0]), self.poses[self.k][1]

    def ball_state(self):
        return BallState(np.array([3.0, 0, 1]), np.zeros(3), bool(self.live[self.k]))

    def send_targets(self, q_target):
        self.k = min(self.k + 1, len(self.poses) - 1)

    def close(self):
        pass


@pytest.mark.parametrize("handover", ["station", "throw"])
def test_loop_and_benchmark_switch_the_same_way_on_the_same_states(exports, handover):
    """A throw (live for 40 steps) knocks the robot 0.6 m aside; it walks back. The deploy loop,
    fed these poses and ball flags, changes mode exactly where the switch the deployment regime
    calls does, and acts with the mode of the step (the switch decides before the action)."""
    n = 200
    live = [10 <= k < 50 for k in range(n)]
    away = np.clip((np.arange(n) - 40) / 20, 0, 1) - np.clip((np.arange(n) - 90) / 60, 0, 1)
    poses = [((0.6 * a, 0.0), 0.1 * a) for a in away]
    switch = ModeSwitch(1, 0.02, handover=handover)
    expect, weights = [], []
    for k in range(n):
        pos = torch.tensor([poses[k][0]], dtype=torch.float32)
        mode = switch.update(torch.tensor([live[k]]), pos, torch.tensor([poses[k][1]], dtype=torch.float32),
                             torch.zeros(1, 2), torch.zeros(1))
        expect.append("walk" if int(mode[0]) == WALK else "dodge")
        switch.mix(torch.ones(1, 29), torch.zeros(1, 29))
        weights.append(float(switch.weight[0]))
    loop = DeployLoop(exports["link_cbf_state"], _Replay(poses, live), exports["walk"], realtime=False,
                      handover=handover)
    dodge_acts, act = [], loop.dodge.act
    loop.dodge.act = lambda obs: dodge_acts.append(len(loop.stats.modes)) or act(obs)
    for _ in range(n):
        loop.step()
    assert loop.stats.modes == expect and loop.stats.blend == pytest.approx(weights, abs=1e-6)  # numpy: float64
    # the dodge policy runs on every step but those the walk policy takes alone (walk mode, its weight at 0)
    before = [float(ModeSwitch(1, 0.02, handover=handover).weight[0])] + weights[:-1]
    alone = [expect[k] == "walk" and before[k] <= 0.0 for k in range(n)]
    assert dodge_acts == [k for k in range(n) if not alone[k]] and (handover == "station" or any(alone))
    assert all(not loop.stats.actions[k].any() for k in range(n) if alone[k])
    first_walk = expect.index("walk", 11)
    assert first_walk == 50 + 25 - 1  # 0.5 s after the ball stopped being live
    if handover == "station":
        assert expect[:10] == ["dodge"] * 10 and expect[-1] == "dodge" and loop.stats.switches == 2
    else:  # the walk policy holds the robot until the throw, then again once it has passed
        assert expect[:10] == ["walk"] * 10 and expect[10:first_walk] == ["dodge"] * (first_walk - 10)
        assert weights[:10] == [0.0] * 10 and weights[10] == 1.0  # no blend at the hand-over
        assert expect[-1] == "walk" and loop.stats.switches == 2
    assert DODGE == 0  # the benchmark's phases key on these values


def test_throw_handover_walks_back_then_holds_a_zero_command():
    """Under ``throw`` the walk policy is commanded toward the station, then zero once there, until
    it drifts away again; a ball hands over at once; station mode never zeroes a walk command."""
    switch = ModeSwitch(1, 0.02, handover="throw")
    home, home_yaw, no_ball = torch.zeros(1, 2), torch.zeros(1), torch.tensor([False])
    away = torch.tensor([[0.8, 0.0]])
    switch.update(no_ball, away, torch.zeros(1), home, home_yaw)
    assert int(switch.mode[0]) == WALK and switch.command(away, torch.zeros(1), home, home_yaw)[0, 0] < -0.3
    near = torch.tensor([[0.05, 0.0]])
    for _ in range(3):  # still for a few steps at the station: arrived
        switch.update(no_ball, near, torch.zeros(1), home, home_yaw)
    assert bool(switch.arrived[0]) and switch.command(near, torch.zeros(1), home, home_yaw).abs().max() == 0
    drift = torch.tensor([[0.2, 0.0]])  # within 2 x the tolerance: keeps holding
    switch.update(no_ball, drift, torch.zeros(1), home, home_yaw)
    assert bool(switch.arrived[0])
    switch.update(no_ball, torch.tensor([[0.4, 0.0]]), torch.zeros(1), home, home_yaw)
    assert not bool(switch.arrived[0])  # drifted off: walks back again
    switch.update(torch.tensor([True]), near, torch.zeros(1), home, home_yaw)
    assert int(switch.mode[0]) == DODGE and float(switch.weight[0]) == 1.0 and not bool(switch.arrived[0])
    with pytest.raises(ValueError, match="handover 'blend'"):
        ModeSwitch(1, 0.02, handover="blend")


# ---------------------------------------------------------------------------- the published exports


def _published_exports() -> list:
    """Every export folder (``policy.pt`` + ``policy.json``) under ``policies/`` and ``results/``."""
    found = {p.parent for root in ("policies", "results") for p in (PROJECT_ROOT / root).rglob("policy.pt")}
    return sorted(p for p in found if (p / "policy.json").is_file())


def test_every_published_export_runs_as_plain_torchscript():
    """The export is the contract for anyone who loads it without this package: every published
    export runs with a plain ``torch.jit.load(path)(obs)`` on float32 observations (its weights
    stored in fp32, as ``policy.json`` says) and gives exactly what ``contract.load_policy`` gives;
    every published ``resume.pt`` reads back against the export beside it."""
    import json

    from pacman_rl.contract import EXPORT_WEIGHTS, load_policy
    from pacman_rl.rl.checkpoint import read_checkpoint

    exports = _published_exports()
    assert PROJECT_ROOT / "policies" / "link_cbf_state" / "export" in exports, exports
    for folder in exports:
        meta = json.loads((folder / "policy.json").read_text())
        plain = torch.jit.load(str(folder / "policy.pt"))
        floats = {str(v.dtype) for v in plain.state_dict().values() if v.is_floating_point()}
        assert floats == {"torch.float32"} and meta["weights"] == EXPORT_WEIGHTS == "float32", (folder, floats)
        obs = torch.randn(3, meta["obs_dim"], generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            got = plain(obs)
            assert got.shape == (3, 29) and torch.equal(got, load_policy(folder)[0](obs)), folder
    for resume in [*(PROJECT_ROOT / "policies").glob("*/resume.pt"), *(PROJECT_ROOT / "results").rglob("resume.pt")]:
        assert read_checkpoint(resume)["iter"] >= 0, resume


def test_an_older_fp16_export_still_loads(tmp_path):
    """An export written with fp16 weights (the format before, observation normaliser in fp32):
    ``load_policy`` runs it in fp32, giving the fp32 export of the same numbers' actions."""
    from pacman_rl.contract import load_policy

    source = PROJECT_ROOT / "policies" / "link_cbf_state" / "export"
    old = tmp_path / "old"
    shutil.copytree(source, old)
    module = torch.jit.load(str(source / "policy.pt"))
    for name, child in module.named_children():
        if "normalizer" not in name:
            child.half()
    module.save(str(old / "policy.pt"))
    obs = torch.randn(4, 390, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        fp16_as_fp32 = load_policy(old)[0](obs)
        module.float()
        torch.testing.assert_close(fp16_as_fp32, module(obs), rtol=0, atol=0)


# ---------------------------------------------------------------------------- no simulator on the robot


def test_the_robot_side_imports_without_warp_or_mujoco_warp():
    code = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('warp', 'mujoco_warp'):
            raise ImportError('blocked: ' + name)
sys.meta_path.insert(0, Block())
import pacman_rl.contract, pacman_rl.switch, pacman_rl.estimator
import pacman_rl.deploy.backend, pacman_rl.deploy.observation, pacman_rl.deploy.perception_node
import pacman_rl.deploy.pose, pacman_rl.deploy.segmenter, pacman_rl.deploy.unitree, pacman_rl.deploy.loop
import pacman_rl.deploy.ball_source, pacman_rl.deploy.joint_filter
import pacman_rl.deploy.reprojection, pacman_rl.deploy.realsense
assert not any(m.split('.')[0] in ('warp', 'mujoco_warp') for m in sys.modules)
print('ok')
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=PROJECT_ROOT)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


# ---------------------------------------------------------------------------- the G1 path


class _Bridge:
    """Stands in for the G1's DDS: LowCmd_ writes drive a MuJoCo robot, LowState_ comes from it."""

    def __init__(self, sim: MujocoBackend, throw_at: int):
        self.sim, self.throw_at, self.handler, self.written = sim, throw_at, None, []

    def state_message(self):
        s = self.sim.read_state()
        motors = [types.SimpleNamespace(q=s.q[i] if i < 29 else 0.0, dq=s.dq[i] if i < 29 else 0.0, tau_est=0.0)
                  for i in range(HG_MOTOR_SLOTS)]
        imu = types.SimpleNamespace(quaternion=list(s.quat), gyroscope=list(s.gyro))
        return types.SimpleNamespace(motor_state=motors, imu_state=imu, mode_machine=5)

    def write(self, msg):
        self.written.append(msg)
        self.sim.send_targets(np.array([m.q for m in msg.motor_cmd[:29]], dtype=np.float64))
        if len(self.written) == self.throw_at:
            self.sim.throw(seeded_throws(1, seed=3), 0)
        self.handler(self.state_message())


def _fake_sdk(bridge: _Bridge) -> dict[str, types.ModuleType]:
    """``unitree_sdk2py``'s import surface, replaced: channels, message types, CRC."""
    def new_cmd():
        return types.SimpleNamespace(mode_pr=0, mode_machine=0, reserve=[0, 0, 0, 0], crc=0, motor_cmd=[
            types.SimpleNamespace(mode=0, q=0.0, dq=0.0, tau=0.0, kp=0.0, kd=0.0) for _ in range(HG_MOTOR_SLOTS)])

    class Publisher:
        def __init__(self, topic, kind):
            self.topic = topic

        def Init(self):
            pass

        def Write(self, msg):
            bridge.write(msg)

    class Subscriber:
        def __init__(self, topic, kind):
            self.topic = topic

        def Init(self, handler, depth):
            bridge.handler = handler
            handler(bridge.state_message())

    class CRC:
        def Crc(self, msg):
            return _mirror(msg).compute_crc()

    channel = types.ModuleType("unitree_sdk2py.core.channel")
    channel.ChannelFactoryInitialize = lambda domain, interface=None: None
    channel.ChannelPublisher, channel.ChannelSubscriber = Publisher, Subscriber
    default = types.ModuleType("unitree_sdk2py.idl.default")
    default.unitree_hg_msg_dds__LowCmd_ = new_cmd
    dds = types.ModuleType("unitree_sdk2py.idl.unitree_hg.msg.dds_")
    dds.LowCmd_, dds.LowState_ = type("LowCmd_", (), {}), type("LowState_", (), {})
    crc = types.ModuleType("unitree_sdk2py.utils.crc")
    crc.CRC = CRC
    mods = {name: types.ModuleType(name) for name in ("unitree_sdk2py", "unitree_sdk2py.core", "unitree_sdk2py.idl",
                                                     "unitree_sdk2py.idl.unitree_hg",
                                                     "unitree_sdk2py.idl.unitree_hg.msg", "unitree_sdk2py.utils")}
    mods.update({channel.__name__: channel, default.__name__: default, dds.__name__: dds, crc.__name__: crc})
    return mods


def _mirror(msg) -> LowCmd:
    return LowCmd(mode_pr=msg.mode_pr, mode_machine=msg.mode_machine, reserve=list(msg.reserve), crc=msg.crc,
                  motor_cmd=[MotorCmd(m.mode, m.q, m.dq, m.tau, m.kp, m.kd) for m in msg.motor_cmd])


@pytest.mark.parametrize("cell", ["link_cbf_fixedcam", "link_cbf_state"])
def test_every_g1_command_of_a_simulated_run_is_valid(exports, cell, monkeypatch):
    """The real (not dry) G1 path for 300 steps, its LowState_ from a MuJoCo robot that its
    LowCmd_s drive, a ball thrown at it: every command has 29 enabled motors with finite targets
    within the joint limits, the policy's gains, 6 disabled spare slots, the echoed mode_machine
    and a CRC over its own bytes. The G1 serves a state policy only with an external ball source."""
    import json

    sim = MujocoBackend()
    bridge = _Bridge(sim, throw_at=5)  # early: the ball meets the policy whatever an untrained policy does next
    for name, module in _fake_sdk(bridge).items():
        monkeypatch.setitem(sys.modules, name, module)
    meta = json.loads((exports[cell] / "policy.json").read_text())
    extra = {"camera": sim.camera} if cell == "link_cbf_fixedcam" else {"ball_source": sim.ball_state}
    robot = G1LowLevel(meta, dry_run=False, **extra)
    loop = DeployLoop(exports[cell], robot, realtime=False)
    for _ in range(300):
        loop.step()
    limits = default_joint_range()
    kp, kd = np.float32(meta["kp"]), np.float32(meta["kd"])
    assert len(bridge.written) == 300
    for msg in bridge.written:
        active, spare = msg.motor_cmd[:29], msg.motor_cmd[29:]
        q = np.array([m.q for m in active])
        assert all(m.mode == 1 for m in active) and all(m.mode == 0 and m.kp == 0 for m in spare)
        assert np.isfinite(q).all() and (q >= limits[:, 0] - 1e-6).all() and (q <= limits[:, 1] + 1e-6).all()
        assert np.array_equal(np.float32([m.kp for m in active]), kp)
        assert np.array_equal(np.float32([m.kd for m in active]), kd)
        assert msg.mode_machine == 5 and msg.crc == _mirror(msg).compute_crc()
    if cell == "link_cbf_fixedcam":
        assert any((obs[384:528] < 1.0).any() for obs in loop.stats.observations)  # the ball reached the policy
