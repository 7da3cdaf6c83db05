"""The release's motor model (SPEC §1): the table, one joint by hand, MuJoCo-Warp and the deploy backend."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import warp as wp

from pacman_rl.config import SimCfg
from pacman_rl.deploy.mujoco_backend import MujocoBackend
from pacman_rl.robot import g1
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import build_model, default_qpos

# SPEC §1, written out again here so the test checks the code against the spec.
SPEC_MOTOR = {  # joint suffix: (peak torque with motion, against motion, Fs, Fd)
    "hip_pitch": (111, 131, 2.4, 0.24), "hip_roll": (111, 131, 2.4, 0.24), "knee": (111, 131, 2.4, 0.24),
    "hip_yaw": (71, 83, 1.6, 0.16), "waist_yaw": (71, 83, 1.6, 0.16),
    "ankle_pitch": (24.8, 31.9, 0.6, 0.06), "ankle_roll": (24.8, 31.9, 0.6, 0.06),
    "waist_roll": (24.8, 31.9, 0.6, 0.06), "waist_pitch": (24.8, 31.9, 0.6, 0.06),
    "shoulder_pitch": (24.8, 25, 0.6, 0.06), "shoulder_roll": (24.8, 25, 0.6, 0.06),
    "shoulder_yaw": (24.8, 25, 0.6, 0.06), "elbow": (24.8, 25, 0.6, 0.06), "wrist_roll": (24.8, 25, 0.6, 0.06),
    "wrist_pitch": (10, 10, 0.6, 0.06), "wrist_yaw": (10, 10, 0.6, 0.06),  # effort limit 10 < curve
}

KNEE = g1.JOINT_NAMES.index("left_knee_joint")
Q0 = 0.669  # the knee's default angle
KP, KD, FS, FD = 99.0984, 6.3088, 2.4, 0.24  # knee (group 7520-22)

# Left knee cases: (Δq = q_target − q, q̇) → (τ, friction force) worked out by hand from the table.
# τ_pd = 99.0984 Δq − 6.3088 q̇; limit 111 where τ_pd·q̇ > 0 (motoring), else 131;
# friction = −(2.4 tanh(q̇/0.01) + 0.24 q̇).
CASES = {
    # τ_pd = 198.1968 − 6.3088 = 191.888, motoring → 111
    "motoring_clipped": (2.0, 1.0, 111.0, -(FS * math.tanh(100.0) + FD * 1.0)),
    # τ_pd = 198.1968 + 6.3088 = 204.5056, braking → 131
    "braking_clipped": (2.0, -1.0, 131.0, FS * math.tanh(100.0) + FD * 1.0),
    # τ_pd = −198.1968 − 6.3088 = −204.5056, braking → −131
    "braking_clipped_negative": (-2.0, 1.0, -131.0, -(FS * math.tanh(100.0) + FD * 1.0)),
    # q̇ = 0: τ_pd = 198.1968, the "against" limit → 131 (not 111); no friction
    "at_rest_clipped": (2.0, 0.0, 131.0, 0.0),
    # τ_pd = 29.72952 − 0.031544 = 29.697976 < 111: unclipped, ctrl = q_target
    "unclipped_slow": (0.3, 0.005, 99.0984 * 0.3 - 6.3088 * 0.005, -(FS * math.tanh(0.5) + FD * 0.005)),
}


def _expected_ctrl(dq, qd, tau):
    """The servo target that makes 99.0984 (ctrl − q) − 6.3088 q̇ equal τ."""
    return Q0 + (tau + KD * qd) / KP


def test_motor_table_matches_spec():
    for j, name in enumerate(g1.JOINT_NAMES):
        suffix = name.removesuffix("_joint").removeprefix("left_").removeprefix("right_")
        with_, against, fs, fd = SPEC_MOTOR[suffix]
        assert (g1.TORQUE_WITH[j], g1.TORQUE_AGAINST[j]) == pytest.approx((with_, against)), name
        assert (g1.FRICTION_STATIC[j], g1.FRICTION_VISCOUS[j]) == pytest.approx((fs, fd)), name
    assert g1.FRICTION_VELOCITY == 0.01
    assert (KP, KD) == pytest.approx((g1.KP[KNEE], g1.KD[KNEE]), abs=1e-4)


@pytest.mark.parametrize("case", CASES)
def test_motor_command_by_hand(case):
    dq, qd, tau, friction = CASES[case]
    q = g1.DEFAULT_JOINT_POS.copy()
    qdot = np.zeros(g1.NUM_JOINTS)
    qdot[KNEE] = qd
    target = q.copy()
    target[KNEE] += dq
    ctrl, damping = g1.motor_command(target, q, qdot)
    assert ctrl[KNEE] == pytest.approx(_expected_ctrl(dq, qd, tau), abs=1e-6)
    assert g1.KP[KNEE] * (ctrl[KNEE] - Q0) - g1.KD[KNEE] * qd == pytest.approx(tau, abs=1e-9 + 1e-6 * abs(tau))
    assert -damping[KNEE] * qd == pytest.approx(friction, abs=1e-9)
    if case == "unclipped_slow":
        assert ctrl[KNEE] == pytest.approx(target[KNEE], abs=1e-12)
    others = np.arange(g1.NUM_JOINTS) != KNEE  # on target, at rest: no torque, the at-rest damping
    np.testing.assert_allclose(ctrl[others], target[others], atol=1e-12)
    np.testing.assert_allclose(damping[others], (g1.FRICTION_STATIC / 0.01 + g1.FRICTION_VISCOUS)[others])


def test_batched_sim_applies_the_model_by_hand(model, index):
    """One substep of MuJoCo-Warp, one world per case: the servo ctrl, the joint damping, the
    actuator force and the damper force of the left knee are the hand-computed numbers."""
    names = list(CASES)
    n = len(names)
    sim = BatchedSim(model, n, "cpu", substeps=1, motor_model=True)
    dq, qd, tau, friction = (torch.tensor([CASES[c][i] for c in names], dtype=torch.float32) for i in range(4))
    qpos = torch.tensor(default_qpos(model, index), dtype=torch.float32).repeat(n, 1)
    qvel = torch.zeros_like(sim.qvel)
    qvel[:, index.joint_qvel[KNEE]] = qd
    sim.write_state(torch.ones(n, dtype=torch.bool), qpos, qvel)
    target = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32).repeat(n, 1)
    target[:, KNEE] += dq
    sim.step(target)

    dof = index.joint_qvel[KNEE]
    expected_ctrl = torch.tensor([_expected_ctrl(*CASES[c][:3]) for c in names], dtype=torch.float32)
    damper = wp.to_torch(sim.data.qfrc_damper)
    torch.testing.assert_close(sim.target, target, rtol=0, atol=0)
    torch.testing.assert_close(sim.ctrl[:, KNEE], expected_ctrl, rtol=0, atol=1e-5)
    torch.testing.assert_close(sim.actuator_force[:, KNEE], tau, rtol=0, atol=1e-4)
    torch.testing.assert_close(damper[:, dof], friction, rtol=0, atol=1e-5)
    torch.testing.assert_close(sim.dof_damping[:, dof] * qd, -friction, rtol=0, atol=1e-5)
    assert sim.dof_damping[3, dof].item() == pytest.approx(FS / 0.01 + FD, rel=1e-6)  # q̇ = 0: the limit
    # the other joints are on target and at rest: no torque; the free joints get no damping
    others = [j for j in range(g1.NUM_JOINTS) if j != KNEE]
    assert sim.actuator_force[:, others].abs().max().item() < 1e-4
    assert not sim.dof_damping[:, index.root_qvel].any() and not sim.dof_damping[:, index.ball_qvel].any()


def test_non_joint_actuators_keep_their_target():
    """With the gimbal, the last ctrl column is the gimbal servo's target, untouched by the model."""
    gimbal = build_model(SimCfg(motor_model=True), gimbal=True)
    sim = BatchedSim(gimbal, 1, "cpu", substeps=1, motor_model=True)
    target = torch.zeros(1, gimbal.nu)
    target[0, : g1.NUM_JOINTS] = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32)
    target[0, -1] = 0.2
    target[0, KNEE] += 2.0  # clipped: the knee's ctrl is rewritten
    sim.step(target)
    assert sim.ctrl[0, -1].item() == pytest.approx(0.2)
    assert sim.ctrl[0, KNEE].item() != pytest.approx(target[0, KNEE].item(), abs=1e-3)
    torch.testing.assert_close(sim.target, target, rtol=0, atol=0)


def test_plain_pd_without_the_model(model, index):
    """``motor_model`` off: ctrl is the target, the effort limit (139) clips, damping stays Fd."""
    sim = BatchedSim(model, 1, "cpu", substeps=1)
    target = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32).unsqueeze(0)
    target[0, KNEE] += 2.0
    sim.step(target)
    assert sim.target.data_ptr() == sim.ctrl.data_ptr()
    torch.testing.assert_close(sim.ctrl, target, rtol=0, atol=0)
    assert sim.actuator_force[0, KNEE].item() == pytest.approx(139.0)
    assert sim.dof_damping.shape == (1, model.nv)
    np.testing.assert_allclose(sim.dof_damping[0, index.joint_qvel].numpy(), g1.FRICTION_VISCOUS, rtol=1e-6)


def test_pinned_joints_at_rest_do_not_chatter(model, index):
    """The robot held in the air at its default targets, one substep per step: the joints come to
    rest, the friction (applied as damping) never drives them back and forth. (Applied as an
    explicit force −Fs·tanh(q̇/0.01), every joint's q̇ flipped sign at every substep, at up to
    0.35 rad/s.)"""
    sim = BatchedSim(model, 1, "cpu", substeps=1, motor_model=True)
    root = torch.tensor([0.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0])
    target = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32).unsqueeze(0)
    qd = []
    for _ in range(100):  # 0.5 s
        qpos, qvel = sim.qpos.clone(), sim.qvel.clone()
        qpos[:, :7], qvel[:, :6] = root, 0.0
        sim.write_state(torch.ones(1, dtype=torch.bool), qpos, qvel)
        sim.step(target)
        qd.append(sim.qvel[0, index.joint_qvel].clone())
    late = torch.stack(qd)[50:].abs().max().item()
    print(f"max |q̇| over the last 0.25 s: {late:.2e} rad/s")
    assert late < 1e-4


@pytest.mark.parametrize("motor_model", [False, True])
def test_deploy_backend_applies_the_model(motor_model):
    """CPU MuJoCo deploy backend, one substep from a knee state of the hand cases."""
    backend = MujocoBackend(SimCfg(substeps=1, motor_model=motor_model), image_size=(4, 2))
    d, ix = backend.data, backend.index
    d.qvel[ix.joint_qvel[KNEE]] = 1.0
    target = g1.DEFAULT_JOINT_POS.copy()
    target[KNEE] += 2.0
    backend.send_targets(target)
    dof = ix.joint_qvel[KNEE]
    if motor_model:  # "motoring_clipped": 111 N·m, friction −(2.4 + 0.24)
        assert d.actuator_force[KNEE] == pytest.approx(111.0, abs=1e-9)
        assert d.qfrc_damper[dof] == pytest.approx(-(FS * math.tanh(100.0) + FD), abs=1e-9)
    else:  # plain PD: 191.888 N·m clipped at the effort limit 139, no friction
        assert d.actuator_force[KNEE] == pytest.approx(139.0)
        assert d.qfrc_damper[dof] == 0.0
