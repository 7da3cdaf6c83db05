"""The 50 Hz deploy loop on the CPU MuJoCo backend, and the sim-to-real observation contract."""

from __future__ import annotations

import json

import numpy as np
import torch
from conftest import cpu_config

from pacman_rl.config import load_config
from pacman_rl.deploy.backend import RobotState
from pacman_rl.contract import policy_metadata
from pacman_rl.deploy.loop import DeployLoop, projected_gravity_np
from pacman_rl.deploy.mujoco_backend import MujocoBackend
from pacman_rl.deploy.observation import ObservationBuilder
from pacman_rl.deploy.perception_node import PerceptionNode
from pacman_rl.contract import actor_layout
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.robot import g1


class _Linear(torch.nn.Module):
    def __init__(self, dim: int, scale: float):
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.weight = torch.nn.Parameter(scale * torch.randn(29, dim, generator=gen))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(obs @ self.weight.t())


def _export(tmp_path, perception: str, scale: float):
    cfg = load_config("base.yaml", [f"env.perception={perception}", "env.camera.supersample=4"])
    layout = actor_layout(4, perception)
    dim = max(s.stop for s in layout.values())
    torch.jit.script(_Linear(dim, scale)).save(str(tmp_path / "policy.pt"))
    (tmp_path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    return tmp_path


def test_zero_action_loop_runs_at_50hz_without_deadline_misses(tmp_path):
    loop = DeployLoop(_export(tmp_path, "state", 0.0), MujocoBackend(), realtime=True)
    stats = loop.run(10.0)
    print(stats.summary())
    assert len(stats.latencies) == 500 and stats.misses == 0
    assert np.allclose(np.stack(stats.targets), g1.DEFAULT_JOINT_POS)  # zero action = the default targets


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
        state = RobotState(q=qpos[ix.joint_qpos], dq=qvel[ix.joint_qvel], quat=qpos[3:7], gyro=qvel[3:6], stamp=k * 0.02)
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
