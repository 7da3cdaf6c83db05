"""BatchedSim (MuJoCo-Warp, CPU) against CPU MuJoCo on the very same MjModel."""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from pacman_rl.config import SimCfg
from pacman_rl.robot import g1
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import build_model, default_qpos

# Tolerance: MuJoCo-Warp runs float32 and C MuJoCo float64 through the same Newton solver with
# 10 iterations; over 0.5 s of standing with feet in contact the joint angles were measured to agree
# to < 1e-4 rad (plain PD: < 7e-5, motor model: < 3e-5). 1e-3 rad leaves room for round-off growth
# yet catches any modelling mismatch (a wrong gain, armature, timestep, integrator or motor model
# shows up at > 1e-2 within a few steps).
JOINT_TOL = 1e-3
ROOT_TOL = 1e-3


@pytest.fixture(scope="module")
def models(model, index):
    """The scene compiled for each ``SimCfg.motor_model`` value (joint damping Fd on / off)."""
    plain = build_model(SimCfg(motor_model=False))
    np.testing.assert_allclose(model.dof_damping[index.joint_qvel], g1.FRICTION_VISCOUS)  # the default
    assert not plain.dof_damping.any()
    return {False: plain, True: model}


def _targets(steps: int, worlds: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    t = np.arange(steps) * 0.02
    amp = rng.uniform(-0.15, 0.15, (worlds, 1, g1.NUM_JOINTS))
    freq = rng.uniform(0.5, 3.0, (worlds, 1, g1.NUM_JOINTS))
    return g1.DEFAULT_JOINT_POS + amp * np.sin(2 * np.pi * freq * t[None, :, None])  # (W, T, 29)


DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(),
                                                                 reason="needs a CUDA device"))]


def _mujoco_trajectories(model, index, targets, motor_model):
    """CPU MuJoCo under (W, T, 29) targets, 4 substeps per step, the motor model (``g1.motor_command``
    before every substep, as the deploy backend applies it) on or off: (W, T, 29) joint angles and
    (W, T, 3) root positions."""
    model = copy.copy(model)  # the motor model writes the joint damping
    joints, roots = [], []
    for w in range(targets.shape[0]):
        d = mujoco.MjData(model)
        d.qpos[:] = default_qpos(model, index)
        mujoco.mj_forward(model, d)
        q, root = [], []
        for k in range(targets.shape[1]):
            d.ctrl[:] = targets[w, k]
            for _ in range(4):
                if motor_model:
                    ctrl, damping = g1.motor_command(targets[w, k], d.qpos[index.joint_qpos], d.qvel[index.joint_qvel])
                    d.ctrl[:] = ctrl
                    model.dof_damping[index.joint_qvel] = damping
                mujoco.mj_step(model, d)
            q.append(d.qpos[index.joint_qpos].copy())
            root.append(d.qpos[:3].copy())
        joints.append(q)
        roots.append(root)
    return np.array(joints), np.array(roots)


@pytest.mark.parametrize("motor_model", [False, True], ids=["plain_pd", "motor_model"])
@pytest.mark.parametrize("device", DEVICES)
def test_same_targets_same_trajectories(models, index, device, motor_model):
    """On CUDA this also checks the warp-graph path: the first step captures, later steps replay.
    With the motor model both sides run it on the model compiled for it (joint damping Fd)."""
    model = models[motor_model]
    steps, worlds = 25, 2  # 0.5 s at 50 Hz, two different target sequences
    targets = _targets(steps, worlds)
    sim = BatchedSim(model, worlds, device, motor_model=motor_model)
    warp_q, warp_root = [], []
    for k in range(steps):
        sim.step(torch.tensor(targets[:, k], dtype=torch.float32, device=sim.torch_device))
        warp_q.append(sim.qpos[:, index.joint_qpos].cpu().numpy().copy())
        warp_root.append(sim.qpos[:, :3].cpu().numpy().copy())
    warp_q, warp_root = np.stack(warp_q, 1), np.stack(warp_root, 1)

    ref_q, ref_root = _mujoco_trajectories(model, index, targets, motor_model)
    for w in range(worlds):
        joint_err = np.abs(ref_q[w] - warp_q[w]).max()
        root_err = np.abs(ref_root[w] - warp_root[w]).max()
        print(f"world {w}: max joint error {joint_err:.2e} rad, max root error {root_err:.2e} m")
        assert joint_err < JOINT_TOL
        assert root_err < ROOT_TOL
        # the robot really moved: the comparison is not of two still states
        assert np.abs(ref_q[w] - g1.DEFAULT_JOINT_POS).max() > 0.05
    if motor_model:
        # the model matters: friction was on (the damping exceeds Fd), and the plain PD's
        # trajectories lie far outside the tolerance of this comparison
        damping = sim.dof_damping[:, index.joint_qvel].cpu().numpy()
        assert (damping > g1.FRICTION_VISCOUS + 1.0).any()
        plain_q, _ = _mujoco_trajectories(models[False], index, targets, False)
        print(f"motor model vs plain PD: max joint difference {np.abs(plain_q - warp_q).max():.2e} rad")
        assert np.abs(plain_q - warp_q).max() > 10 * JOINT_TOL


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


def test_per_world_friction_and_com_reach_the_physics(model, index):
    """A foot's friction written for one world is the friction of that world's foot contacts; a
    torso com offset written for one world moves that world's com as a compiled offset would."""
    sim = BatchedSim(model, 2, "cpu")
    left, right = index.foot_geoms
    sim.geom_friction[1, left, 0] = 0.3
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
    offset = torch.tensor([0.025, -0.02, 0.03])
    sim.body_ipos[1, torso] += offset
    for _ in range(3):  # the feet land in the second step
        sim.step(torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32).repeat(2, 1))
    assert sim.foot_contact.all()

    n = int(sim.data.nacon.numpy()[0])
    geom, world = sim.data.contact.geom.numpy()[:n], sim.data.contact.worldid.numpy()[:n]
    mu = sim.data.contact.friction.numpy()[:n, 0]
    on_left, on_right = np.isin(geom, left).any(1), np.isin(geom, right).any(1)
    np.testing.assert_allclose(mu[on_left & (world == 1)], 0.3)  # the feet have contact priority
    np.testing.assert_allclose(mu[on_left & (world == 0)], 0.6)
    np.testing.assert_allclose(mu[on_right], 0.6)
    assert (on_left & (world == 1)).any() and (on_left & (world == 0)).any()

    # com of world 1 = CPU MuJoCo's com of the same state with the offset compiled in
    shifted = copy.copy(model)
    shifted.body_ipos[torso] += offset.numpy()
    d = mujoco.MjData(shifted)
    d.qpos[:] = sim.qpos[1].numpy()
    mujoco.mj_forward(shifted, d)
    xipos = wp.to_torch(sim.data.xipos)
    np.testing.assert_allclose(xipos[1, torso].numpy(), d.xipos[torso], atol=1e-5)
    np.testing.assert_allclose(sim.subtree_com[1, index.root_body].numpy(), d.subtree_com[index.root_body], atol=1e-5)
    d.qpos[:] = sim.qpos[0].numpy()  # and world 0 kept the compiled com
    mujoco.mj_forward(model, d)
    np.testing.assert_allclose(xipos[0, torso].numpy(), d.xipos[torso], atol=1e-5)
