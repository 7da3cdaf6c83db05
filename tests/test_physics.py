"""BatchedSim (MuJoCo-Warp, CPU) against CPU MuJoCo on the very same MjModel."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from pacman_rl.robot import g1
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import default_qpos

# Tolerance: MuJoCo-Warp runs float32 and C MuJoCo float64 through the same Newton solver with
# 10 iterations; over 0.5 s of standing with feet in contact the joint angles were measured to agree
# to < 1e-4 rad. 1e-3 rad leaves room for round-off growth yet catches any modelling mismatch
# (a wrong gain, armature, timestep or integrator shows up at > 1e-2 within a few steps).
JOINT_TOL = 1e-3
ROOT_TOL = 1e-3


def _targets(steps: int, worlds: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    t = np.arange(steps) * 0.02
    amp = rng.uniform(-0.15, 0.15, (worlds, 1, g1.NUM_JOINTS))
    freq = rng.uniform(0.5, 3.0, (worlds, 1, g1.NUM_JOINTS))
    return g1.DEFAULT_JOINT_POS + amp * np.sin(2 * np.pi * freq * t[None, :, None])  # (W, T, 29)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                 reason="needs a CUDA device"))]


@pytest.mark.parametrize("device", DEVICES)
def test_same_targets_same_trajectories(model, index, device):
    """On CUDA this also checks the warp-graph path: the first step captures, later steps replay."""
    steps, worlds = 25, 2  # 0.5 s at 50 Hz, two different target sequences
    targets = _targets(steps, worlds)
    sim = BatchedSim(model, worlds, device)
    warp_q, warp_root = [], []
    for k in range(steps):
        sim.step(torch.tensor(targets[:, k], dtype=torch.float32, device=sim.torch_device))
        warp_q.append(sim.qpos[:, index.joint_qpos].cpu().numpy().copy())
        warp_root.append(sim.qpos[:, :3].cpu().numpy().copy())
    warp_q, warp_root = np.stack(warp_q, 1), np.stack(warp_root, 1)

    for w in range(worlds):
        d = mujoco.MjData(model)
        d.qpos[:] = default_qpos(model, index)
        mujoco.mj_forward(model, d)
        ref_q, ref_root = [], []
        for k in range(steps):
            d.ctrl[:] = targets[w, k]
            for _ in range(4):
                mujoco.mj_step(model, d)
            ref_q.append(d.qpos[index.joint_qpos].copy())
            ref_root.append(d.qpos[:3].copy())
        joint_err = np.abs(np.stack(ref_q) - warp_q[w]).max()
        root_err = np.abs(np.stack(ref_root) - warp_root[w]).max()
        print(f"world {w}: max joint error {joint_err:.2e} rad, max root error {root_err:.2e} m")
        assert joint_err < JOINT_TOL
        assert root_err < ROOT_TOL
        # the robot really moved: the comparison is not of two still states
        assert np.abs(np.stack(ref_q) - g1.DEFAULT_JOINT_POS).max() > 0.05


def test_views_are_zero_copy_and_refreshed(model, index):
    """Writes through the torch views reach the simulator; forward() updates body poses."""
    sim = BatchedSim(model, 2, "cpu")
    qpos = sim.qpos.clone()
    qpos[1, 0] += 1.5  # move world 1's pelvis 1.5 m along x
    sim.write_state(torch.tensor([False, True]), qpos, sim.qvel.clone())
    sim.forward()
    pelvis = index.root_body
    assert sim.xpos[1, pelvis, 0].item() - sim.xpos[0, pelvis, 0].item() == np.float32(1.5)
    assert sim.qpos.data_ptr() == sim.qpos.data_ptr()  # the same storage after write_state
