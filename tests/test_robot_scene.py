"""The G1 facts in the compiled scene: joint order, actuator table, default pose, camera, gimbal."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from pacman_rl.robot import g1
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import BALL_MAX_RADIUS, SceneIndex, build_model, default_qpos

# SPEC §1 table, written out again here so the test checks the code against the spec.
SPEC_GAINS = {  # joint suffix: (kp, kd, effort)
    "hip_pitch": (99.0984, 6.3088, 139), "hip_roll": (99.0984, 6.3088, 139), "knee": (99.0984, 6.3088, 139),
    "hip_yaw": (40.1792, 2.5579, 88), "waist_yaw": (40.1792, 2.5579, 88),
    "ankle_pitch": (28.5012, 1.8144, 50), "ankle_roll": (28.5012, 1.8144, 50),
    "waist_roll": (28.5012, 1.8144, 50), "waist_pitch": (28.5012, 1.8144, 50),
    "shoulder_pitch": (14.2506, 0.9072, 25), "shoulder_roll": (14.2506, 0.9072, 25),
    "shoulder_yaw": (14.2506, 0.9072, 25), "elbow": (14.2506, 0.9072, 25), "wrist_roll": (14.2506, 0.9072, 25),
    "wrist_pitch": (8.6110, 0.5482, 10), "wrist_yaw": (8.6110, 0.5482, 10),
}


def _suffix(name):
    return name.removesuffix("_joint").removeprefix("left_").removeprefix("right_")


def test_joint_order_is_mjcf_depth_first(model, index):
    hinge = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)
             if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert tuple(hinge) == g1.JOINT_NAMES
    assert np.all(np.diff(index.joint_qpos) == 1)  # contiguous, increasing: depth-first
    assert [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0])
            for a in range(model.nu)] == list(g1.JOINT_NAMES)


def test_actuator_table_matches_spec(model):
    for a, name in enumerate(g1.JOINT_NAMES):
        kp, kd, effort = SPEC_GAINS[_suffix(name)]
        assert model.actuator_gainprm[a, 0] == pytest.approx(kp, abs=1e-3), name
        assert model.actuator_biasprm[a, 1] == pytest.approx(-kp, abs=1e-3), name
        assert model.actuator_biasprm[a, 2] == pytest.approx(-kd, abs=1e-3), name
        assert tuple(model.actuator_forcerange[a]) == (-effort, effort), name
        dof = model.jnt_dofadr[model.actuator_trnid[a, 0]]
        assert model.dof_armature[dof] == pytest.approx(kp / (2 * np.pi * 10) ** 2, rel=1e-4), name
    scale = dict(zip(g1.JOINT_NAMES, g1.ACTION_SCALE))
    assert scale["left_hip_pitch_joint"] == pytest.approx(0.3507, abs=1e-4)
    assert scale["right_hip_yaw_joint"] == pytest.approx(0.5475, abs=1e-4)
    assert scale["left_ankle_roll_joint"] == pytest.approx(0.4386, abs=1e-4)
    assert scale["right_elbow_joint"] == pytest.approx(0.4386, abs=1e-4)
    assert scale["left_wrist_yaw_joint"] == pytest.approx(0.2903, abs=1e-4)


def test_simulation_options(model):
    assert model.opt.timestep == 0.005
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert (model.opt.iterations, model.opt.ls_iterations) == (10, 20)


def _knee_force(m, d, index, q_offset, qdot, target_offset):
    knee = g1.JOINT_NAMES.index("left_knee_joint")
    d.qpos[:] = default_qpos(m, index)
    d.qvel[:] = 0.0
    d.qpos[index.joint_qpos[knee]] += q_offset
    d.qvel[index.joint_qvel[knee]] = qdot
    d.ctrl[:] = g1.DEFAULT_JOINT_POS
    d.ctrl[knee] = g1.DEFAULT_JOINT_POS[knee] + target_offset
    mujoco.mj_forward(m, d)
    return d.actuator_force[knee]


def test_actuator_step_response_shows_kp_kd_and_limit(model, index):
    """A knee step target: small steps give kp·Δ − kd·q̇, large steps saturate at 139 N·m."""
    d = mujoco.MjData(model)
    kp, kd, effort = SPEC_GAINS["knee"]
    assert _knee_force(model, d, index, 0.0, 0.0, 0.1) == pytest.approx(kp * 0.1, rel=1e-4)
    assert _knee_force(model, d, index, 0.0, 2.0, 0.0) == pytest.approx(-kd * 2.0, rel=1e-4)
    assert _knee_force(model, d, index, 0.05, -1.0, 0.1) == pytest.approx(kp * 0.05 + kd, rel=1e-4)
    assert _knee_force(model, d, index, 0.0, 0.0, 2.0) == pytest.approx(effort)
    assert _knee_force(model, d, index, 0.0, 0.0, -2.0) == pytest.approx(-effort)


def test_batched_actuators_track_a_step_target(model, index):
    """On MuJoCo-Warp, root pinned in the air: a +2 rad knee step saturates at 139 N·m and is then
    tracked; a +0.1 rad step starts at exactly kp · 0.1 (q̇ = 0)."""
    sim = BatchedSim(model, 2, "cpu", substeps=1)
    knee = g1.JOINT_NAMES.index("left_knee_joint")
    kp, _, effort = SPEC_GAINS["knee"]
    root = torch.tensor([0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0])  # lifted clear of the floor
    targets = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32).repeat(2, 1)
    targets[0, knee] += 2.0
    targets[1, knee] += 0.1
    forces, qs = [], []
    for _ in range(80):  # 0.4 s
        qpos, qvel = sim.qpos.clone(), sim.qvel.clone()
        qpos[:, :7], qvel[:, :6] = root, 0.0
        sim.write_state(torch.ones(2, dtype=torch.bool), qpos, qvel)
        sim.step(targets)
        forces.append(sim.actuator_force[:, knee].clone())
        qs.append(sim.qpos[:, index.joint_qpos[knee]].clone())
    forces, qs = torch.stack(forces), torch.stack(qs)
    assert forces[0, 0].item() == pytest.approx(effort, abs=1e-3)  # kp · 2 rad = 198 N·m, clipped
    assert forces[0, 1].item() == pytest.approx(kp * 0.1, rel=1e-4)
    assert forces.abs().max().item() <= effort + 1e-3
    np.testing.assert_allclose(qs[-1].numpy(), targets[:, knee].numpy(), atol=0.03)


def test_head_camera_pose(model, index):
    d = mujoco.MjData(model)
    d.qpos[:] = default_qpos(model, index)
    mujoco.mj_forward(model, d)
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
    expect = d.xpos[torso] + d.xmat[torso].reshape(3, 3) @ np.array([0.08, 0.0, 0.45])
    np.testing.assert_allclose(d.cam_xpos[index.camera], expect, atol=1e-9)
    optical_axis = -d.cam_xmat[index.camera].reshape(3, 3)[:, 2]  # cameras look along −z
    pitch = np.degrees(np.arcsin(optical_axis[2]))
    assert pitch == pytest.approx(20.0, abs=1e-6) and optical_axis[0] > 0.9
    assert model.cam_fovy[index.camera] == pytest.approx(54.0)


def test_gimbal_flag_adds_one_pitch_joint():
    plain, gimbal = build_model(), build_model(gimbal=True)
    ix = SceneIndex.from_model(gimbal)
    assert gimbal.nq == plain.nq + 1 and gimbal.nu == plain.nu + 1
    assert ix.gimbal_qpos is not None and SceneIndex.from_model(plain).gimbal_qpos is None
    j = mujoco.mj_name2id(gimbal, mujoco.mjtObj.mjOBJ_JOINT, "gimbal_pitch")
    np.testing.assert_allclose(np.degrees(gimbal.jnt_range[j]), [-30.0, 30.0])


def test_per_world_ball_radius_without_recompiling(model, index):
    """Balls of radius 0.075 and 0.125 dropped on the floor come to rest at their radius."""
    sim = BatchedSim(model, 2, "cpu", substeps=4)
    sim.set_ball_radius(torch.tensor([True, True]), torch.tensor([0.075, BALL_MAX_RADIUS]))
    qpos = sim.qpos.clone()
    b = index.ball_qpos.start
    qpos[:, b : b + 3] = torch.tensor([5.0, 0.0, 0.3])
    sim.write_state(torch.ones(2, dtype=torch.bool), qpos, torch.zeros_like(sim.qvel))
    for _ in range(25):
        sim.step()
    z = sim.qpos[:, b + 2]
    np.testing.assert_allclose(z.numpy(), [0.075, BALL_MAX_RADIUS], atol=2e-3)
    inertia = sim.body_inertia[:, index.ball_body, 0]
    np.testing.assert_allclose(inertia.numpy(), 0.4 * 0.136 * np.array([0.075, 0.125]) ** 2, rtol=1e-5)
