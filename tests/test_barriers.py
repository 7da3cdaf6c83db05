"""Barriers (envs/barriers.py): link table, Jacobians vs CPU MuJoCo, Link-CBF, Joint-CBF projection."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from pacman_rl.envs import barriers as B
from pacman_rl.robot import g1
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import build_model

# Tolerances.
# float64 CPU-MuJoCo inputs: our Jacobian and MuJoCo's mj_jac are the same cross products in a
# different order, so they agree to round-off (measured ~1e-16); 1e-5 is the asked-for bound.
JAC_TOL_F64 = 1e-5
# float32 MuJoCo-Warp views: anchors and axes carry ~1e-7 relative round-off times lever arms < 1 m;
# measured 1.8e-7. 1e-4 catches a wrong column (which is off by ~1e-1) with wide room.
JAC_TOL_F32 = 1e-4
# Central difference of h over control steps (Δt = 0.02 s), against ḣ up to ~5.6 m/s. Smooth scene:
# the truncation Δt²/6 · d³h/dt³ (≈ 0.01 m/s for a ball passing 1 m away at 5.6 m/s) plus the servo
# targets changing once per step; measured 0.021 m/s. Full scene: foot contacts and self-contacts
# make velocities jump inside a step; measured 0.10 m/s. A dropped ω × r term or a stale cvel shows
# up at the point speeds (≈ 1–2 m/s for the swinging arms).
HDOT_TOL = {"smooth": 0.03, "full": 0.15}


@pytest.fixture(scope="module")
def table(model, index):
    return B.LinkTable.from_model(model, index)


def _random_qpos(model, index, rng) -> np.ndarray:
    """Random root pose (position, unit quaternion) and joint angles inside their limits."""
    qpos = model.qpos0.copy()
    quat = rng.normal(size=4)
    qpos[index.root_qpos] = [*rng.uniform(-1, 1, 2), rng.uniform(0.4, 1.0), *quat / np.linalg.norm(quat)]
    lo, hi = index.joint_range.T
    qpos[index.joint_qpos] = rng.uniform(lo, hi)
    return qpos


def _point_index(table, geom: str, k: int = 0) -> int:
    return [i for i, g in enumerate(table.geom_names) if g == geom][k]


# ---------------------------------------------------------------------------- link table


def test_link_table_describe_and_coverage(model, index, table):
    """Every collision geom is in the table, and the spheres' union covers each physical geom."""
    print("\n" + table.describe())
    P = table.num_points
    assert table.local_pos.shape == (P, 3) and table.radius.shape == (P,) and table.body.shape == (P,)
    assert len(table.body_names) == len(table.geom_names) == P
    assert torch.allclose(table.radius - table.geom_radius, torch.full((P,), 0.05))
    assert set(table.body.tolist()) == {int(model.geom_bodyid[g]) for g in index.robot_geoms}
    assert table.point_joint_mask[0].sum() == 0  # the pelvis: no actuated joint moves it
    hand = _point_index(table, "left_hand_collision")
    # shoulder ×3, elbow, wrist ×3 and the waist ×3 move the left hand; no leg joint does
    assert table.point_joint_mask[hand].sum() == 10

    # Coverage: points sampled on the surface of every physical capsule/sphere lie in some sphere of
    # the same body (radius ρ − 1e-9), so the barrier is at least as conservative as the geometry.
    rng = np.random.default_rng(0)
    worst = math.inf
    for g in index.robot_geoms:
        c, axis, half = B._capsule_axis(model, int(g))
        r = model.geom_size[g, 0]
        d = rng.normal(size=(400, 3))
        surface = c + rng.uniform(-half, half, (400, 1)) * axis + r * d / np.linalg.norm(d, axis=1, keepdims=True)
        mine = (table.body == int(model.geom_bodyid[g])).numpy()
        centres, rho = table.local_pos.numpy()[mine], table.radius.numpy()[mine]
        slack = (rho[None] - np.linalg.norm(surface[:, None] - centres[None], axis=-1)).max(1)  # (400,)
        worst = min(worst, slack.min())
    print(f"coverage: smallest slack of a physical surface point inside the spheres {worst * 1e3:.1f} mm")
    assert worst > 0.0


# ---------------------------------------------------------------------------- kinematics


def test_jacobian_and_point_velocity_match_mujoco(model, index, table):
    """J (3×29 at the actuated dofs) = mj_jac at every table point, 20 random configurations; the
    point velocity from cvel = full mj_jac · qvel; once more through BatchedSim's float32 views."""
    rng = np.random.default_rng(1)
    t64 = table.to(dtype=torch.float64)
    d = mujoco.MjData(model)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    jac_err = vel_err = 0.0
    qposes = []
    for _ in range(20):
        d.qpos[:] = _random_qpos(model, index, rng)
        d.qvel[:] = rng.normal(size=model.nv)
        mujoco.mj_forward(model, d)
        qposes.append(d.qpos.copy())
        frames = B.frames_from_mjdata(d, index.root_body)
        pos, vel = B.link_points(t64, frames)  # (1, P, 3)
        anchor = frames.joint_anchor_w[:, t64.joint_ids].unsqueeze(1)  # (1, 1, 29, 3)
        axis = frames.joint_axis_w[:, t64.joint_ids].unsqueeze(1)
        jac = B.point_jacobian(pos, t64.point_joint_mask[None], anchor, axis)[0].numpy()  # (P, 3, 29)
        for k in range(table.num_points):
            mujoco.mj_jac(model, d, jacp, jacr, pos[0, k].numpy(), int(table.body[k]))
            jac_err = max(jac_err, np.abs(jac[k] - jacp[:, index.joint_qvel]).max())
            vel_err = max(vel_err, np.abs(vel[0, k].numpy() - jacp @ d.qvel).max())
    print(f"float64: max |J - mj_jac| {jac_err:.1e}, max |v_point - J_full qvel| {vel_err:.1e} m/s")
    assert jac_err < JAC_TOL_F64
    assert vel_err < JAC_TOL_F64

    # The env's path: BatchedSim float32 views → link_jacobian of the argmin-style gathered point.
    sim = BatchedSim(model, 2, "cpu")
    qpos = torch.tensor(np.stack(qposes[:2]), dtype=torch.float32)
    sim.write_state(torch.ones(2, dtype=torch.bool), qpos, torch.zeros_like(sim.qvel))
    sim.forward()
    frames = B.robot_frames(sim, index.root_body)
    pos, _ = B.link_points(table, frames)
    err32 = 0.0
    for k in range(table.num_points):
        point = torch.full((2,), k)
        jac = B.link_jacobian(table, frames, point, pos[:, k])  # (2, 3, 29)
        for w in range(2):
            d.qpos[:] = qposes[w]
            mujoco.mj_kinematics(model, d)
            mujoco.mj_comPos(model, d)
            mujoco.mj_jac(model, d, jacp, jacr, pos[w, k].double().numpy(), int(table.body[k]))
            err32 = max(err32, np.abs(jac[w].numpy() - jacp[:, index.joint_qvel]).max())
    print(f"float32 BatchedSim: max |J - mj_jac| {err32:.1e}")
    assert err32 < JAC_TOL_F32


# ---------------------------------------------------------------------------- Link-CBF


def _ball_state(sim, index, mask, pos, vel):
    qpos, qvel = sim.qpos.clone(), sim.qvel.clone()
    qpos[:, index.ball_qpos.start : index.ball_qpos.start + 3] = pos
    qvel[:, index.ball_qvel.start : index.ball_qvel.start + 3] = vel
    qvel[:, index.ball_qvel.start + 3 : index.ball_qvel.stop] = 0.0
    sim.write_state(mask, qpos, qvel)


def _link_cbf_of(sim, index, table, gate):
    pos, vel = B.link_points(table, B.robot_frames(sim, index.root_body))
    ball_pos = sim.qpos[:, index.ball_qpos][:, :3]
    ball_vel = sim.qvel[:, index.ball_qvel][:, :3]
    return B.link_cbf(ball_pos, ball_vel, sim.ball_radius, pos, vel, table.radius, gate), pos


@pytest.mark.parametrize("scene", ["smooth", "full"])
def test_link_cbf_hdot_matches_finite_difference(scene, index, table):
    """ḣ of every point vs the central difference of h over consecutive control steps, with the
    ball thrown past the robot (no contact) and the robot moving under random sinusoidal targets.

    ``smooth``: the scene with constraints off (no contacts, no joint limits; the robot falls freely
    while its servos swing the limbs), so trajectories are smooth and only the difference's
    truncation remains; ``full``: the training scene, where foot contacts and the odd self-contact
    make velocities jump within a step.

    MuJoCo's Euler/implicitfast step moves positions with the *updated* velocity
    (x_{j+1} = x_j + dt v_{j+1}), so the difference of positions over two control steps estimates
    the velocities half a physics step later than the state's; the velocities are shifted by that
    half step (linear interpolation between neighbouring control steps) before forming ḣ. Unshifted,
    the ball's gravity alone leaves a bias of up to g·dt/2 = 0.025 m/s.
    """
    model = build_model()
    if scene == "smooth":
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    n, steps = 3, 14
    sim = BatchedSim(model, n, "cpu")
    start = torch.tensor([[2.5, 0.0, 1.0], [2.5, 0.5, 0.7], [2.2, -0.4, 1.3]])
    aim = torch.tensor([[0.0, 0.6, 1.0], [0.0, -0.55, 0.6], [0.0, 0.0, 1.75]])  # beside / over the robot
    flight = 0.5
    vel = (aim - start) / flight
    vel[:, 2] += 0.5 * 9.81 * flight
    _ball_state(sim, index, torch.ones(n, dtype=torch.bool), start, vel)
    sim.forward()
    rng = np.random.default_rng(2)
    amp = torch.tensor(rng.uniform(-0.3, 0.3, (n, g1.NUM_JOINTS)), dtype=torch.float32)
    freq = torch.tensor(rng.uniform(0.5, 2.0, (n, g1.NUM_JOINTS)), dtype=torch.float32)
    default = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32)
    states = []
    for k in range(steps):
        ctrl = sim.ctrl.clone()
        ctrl[:, : g1.NUM_JOINTS] = default + amp * torch.sin(2 * math.pi * freq * k * sim.control_dt)
        sim.step(ctrl)
        assert not sim.ball_hit.any()
        pos, vel = B.link_points(table, B.robot_frames(sim, index.root_body))
        states.append([x.double().clone() for x in (sim.qpos[:, index.ball_qpos][:, :3],
                                                    sim.qvel[:, index.ball_qvel][:, :3], pos, vel)])
    ball_pos, ball_vel, pos, vel = (torch.stack(x) for x in zip(*states))  # (T, N, 3) / (T, N, P, 3)
    radius = sim.ball_radius.double()

    def clearance(bp, bv, p, v):  # the module's h, ḣ over the (T, N) frames at once
        t = bp.shape[0]
        h, hdot = B.link_clearance(bp.flatten(0, 1), bv.flatten(0, 1), radius.repeat(t), p.flatten(0, 1),
                                   v.flatten(0, 1), table.radius.double())
        return h.view(t, n, -1), hdot.view(t, n, -1)

    h, hdot = clearance(ball_pos, ball_vel, pos, vel)  # (T, N, P)
    fd = (h[2:] - h[:-2]) / (2 * sim.control_dt)
    shift = model.opt.timestep / (4 * sim.control_dt)  # (dt/2) / (2Δt) of the central span
    _, hdot_shifted = clearance(ball_pos[1:-1], ball_vel[1:-1] + shift * (ball_vel[2:] - ball_vel[:-2]),
                                pos[1:-1], vel[1:-1] + shift * (vel[2:] - vel[:-2]))
    err = (fd - hdot_shifted).abs()
    raw = (fd - hdot[1:-1]).abs()
    print(f"[{scene}] ḣ vs central difference: max {err.max():.4f} m/s, mean {err.mean():.4f} m/s "
          f"(unshifted: max {raw.max():.4f}, mean {raw.mean():.4f}); |ḣ| up to {hdot.abs().max():.2f} m/s, "
          f"robot points up to {vel.norm(dim=-1).max():.2f} m/s, min clearance {h.min():.3f} m")
    assert h.min() > 0.0  # a clean fly-by: no overlap, h stays smooth
    assert err.max() < HDOT_TOL[scene]


def test_link_cbf_gating_and_most_threatened_limb(model, index, table):
    """r_clear < 0 and the argmin is the approached limb (hand, shin, head); exactly 0 for a
    receding far ball, a ball not in flight, and a ball slower than 0.1 m/s."""
    cases = [  # (target geom, its point, approach direction from the point, speed)
        ("left_hand_collision", 0, (0.3, 1.0, 0.0), 6.0),
        ("left_shin_collision", 1, (1.0, 0.6, 0.0), 6.0),
        ("head_collision", 0, (1.0, 0.0, 0.2), 6.0),
        ("left_hand_collision", 0, (0.3, 1.0, 0.0), 6.0),  # not in flight
        ("left_hand_collision", 0, (0.3, 1.0, 0.0), 0.05),  # in flight but (nearly) still
    ]
    n = len(cases) + 1
    sim = BatchedSim(model, n, "cpu")
    pos, _ = B.link_points(table, B.robot_frames(sim, index.root_body))
    rho_b = sim.ball_radius[0].item()
    ball_pos, ball_vel = torch.zeros(n, 3), torch.zeros(n, 3)
    for w, (geom, k, u, speed) in enumerate(cases):
        i = _point_index(table, geom, k)
        u = torch.tensor(u) / torch.tensor(u).norm()
        ball_pos[w] = pos[w, i] + (rho_b + table.radius[i] + 0.3) * u  # 0.3 m clearance
        ball_vel[w] = -speed * u
    ball_pos[-1], ball_vel[-1] = torch.tensor([3.0, 0.0, 1.0]), torch.tensor([5.0, 0.0, 0.0])  # far, receding
    _ball_state(sim, index, torch.ones(n, dtype=torch.bool), ball_pos, ball_vel)
    sim.forward()
    in_flight = torch.tensor([True, True, True, False, True, True])
    gate = B.threat_gate(in_flight, sim.qvel[:, index.ball_qvel][:, :3])
    assert gate.tolist() == [True, True, True, False, False, True]
    out, _ = _link_cbf_of(sim, index, table, gate)
    names = [(table.body_names[i], table.geom_names[i]) for i in out.point.tolist()]
    print("r_clear", [round(x, 3) for x in out.r_clear.tolist()], "argmin", names[:3])
    assert names[0][0] in ("left_wrist_yaw_link", "left_wrist_pitch_link")
    assert names[1][0] == "left_knee_link"
    assert names[2] == ("torso_link", "head_collision")
    assert (out.r_clear[:3] < 0).all() and (out.r_clear >= -B.LINK_CLIP).all()
    assert out.r_clear[:3].tolist() == [-B.LINK_CLIP] * 3  # 6 m/s closing saturates the clip
    assert out.r_clear[3:].tolist() == [0.0, 0.0, 0.0]  # exactly zero
    assert (out.h[-1] > 2.0).all() and (out.h_dot[-1] > 0).all()  # the far ball: positive and receding


# ---------------------------------------------------------------------------- Joint-CBF


def test_projection_is_the_closest_point_of_the_halfspace():
    """v* satisfies ηᵀv* ≤ b, equals v_des where the constraint holds / the gate is off / η = 0,
    and matches SLSQP's solution of min ‖v − v_des‖² s.t. ηᵀv ≤ b."""
    g = torch.Generator().manual_seed(3)
    n, j = 400, g1.NUM_JOINTS
    v_des = 5 * torch.randn(n, j, generator=g, dtype=torch.float64)
    eta = torch.randn(n, j, generator=g, dtype=torch.float64)
    b = 10 * torch.randn(n, generator=g, dtype=torch.float64)
    gate = torch.rand(n, generator=g) > 0.2
    eta[:10] = 0.0  # uncontrollable: no correction possible
    v = B.project_halfspace(v_des, eta, b, gate)
    slack = (eta * v).sum(-1) - b
    violated = (eta * v_des).sum(-1) > b
    acts = gate & violated & (eta.square().sum(-1) > B.ETA_EPS)
    assert acts.sum() > 100 and (~acts).sum() > 50
    assert (slack[acts].abs() < 1e-9).all()  # on the boundary, to round-off
    assert torch.equal(v[~acts], v_des[~acts])  # bit-identical where idle
    # the correction is along η (the half-space's normal) — checked against a generic QP solver
    qp_err = 0.0
    for i in torch.nonzero(acts).flatten()[:15].tolist():
        vd, e, bi = v_des[i].numpy(), eta[i].numpy(), b[i].item()
        res = minimize(lambda x, vd=vd: np.sum((x - vd) ** 2), np.zeros(j), jac=lambda x, vd=vd: 2 * (x - vd),
                       method="SLSQP", options={"ftol": 1e-12, "maxiter": 200},
                       constraints=[{"type": "ineq", "fun": lambda x, bi=bi, e=e: bi - e @ x,
                                     "jac": lambda x, e=e: -e}])
        assert res.success
        qp_err = max(qp_err, np.abs(res.x - v[i].numpy()).max())
    # brute force: no feasible point among many random ones near v_des is closer than v*
    i = int(torch.nonzero(acts).flatten()[0])
    cand = v_des[i] + 3 * torch.randn(20000, j, generator=g, dtype=torch.float64)
    feasible = cand[(cand @ eta[i]) <= b[i]]
    best = (feasible - v_des[i]).norm(dim=-1).min()
    print(f"projection vs SLSQP: max |Δv| {qp_err:.1e} rad/s; ‖v*−v_des‖ {(v[i] - v_des[i]).norm():.3f} "
          f"≤ best of {len(feasible)} random feasible points {best:.3f}")
    assert qp_err < 1e-5
    assert (v[i] - v_des[i]).norm() <= best


def test_urgency_margin():
    t = torch.tensor([0.0, 0.15, 0.3, 1.0, math.inf])
    assert B.urgency_margin(t, 1.0, 0.3).tolist() == pytest.approx([1.0, 0.5, 0.0, 0.0, 0.0])


def test_joint_cbf_constraint_is_the_cbf_condition(model, index, table):
    """With the base still, ηᵀq̇ ≤ b is ḣ + α h ≥ δ for the squared barrier of i* (CPU MuJoCo, float64);
    on a BatchedSim state with a closing ball, v* obeys the constraint, the +filter target is
    q + v* Δt, and everything is idle without a ball in flight."""
    rng = np.random.default_rng(4)
    t64 = table.to(dtype=torch.float64)
    d = mujoco.MjData(model)
    cbf_err = 0.0
    for _ in range(5):
        d.qpos[:] = _random_qpos(model, index, rng)
        d.qvel[:] = 0.0
        d.qvel[index.joint_qvel] = rng.normal(size=g1.NUM_JOINTS)
        mujoco.mj_forward(model, d)
        frames = B.frames_from_mjdata(d, index.root_body)
        pos, vel = B.link_points(t64, frames)
        i = int(rng.integers(1, table.num_points))  # not the pelvis, which the joints cannot move
        ball_pos = pos[:, i] + torch.tensor(rng.normal(size=3) * 0.4)
        ball_vel = torch.tensor(rng.normal(size=(1, 3)) * 3)
        radius = torch.tensor([0.1], dtype=torch.float64)
        q = torch.tensor(d.qpos[index.joint_qpos][None])
        out = B.joint_cbf(t64, frames, pos, vel, ball_pos, ball_vel, radius, torch.tensor([True]), q, q, 0.02)
        k = out.point
        r = ball_pos - pos[0, k]
        hdot = 2 * (r * (ball_vel - vel[0, k])).sum(-1)  # exact ḣ of the squared barrier of i*
        qdot = torch.tensor(d.qvel[index.joint_qvel][None])
        # b − ηᵀq̇ = α h + ḣ − δ
        lhs = out.b - (out.eta * qdot).sum(-1)
        rhs = B.JOINT_ALPHA * out.h[0, k] + hdot - out.delta
        cbf_err = max(cbf_err, (lhs - rhs).abs().item())
    print(f"b − ηᵀq̇ vs α h + ḣ − δ (float64): max error {cbf_err:.1e} m²/s")
    assert cbf_err < 1e-10

    # BatchedSim: balls closing on the left hand in 3 of 4 worlds; the 4th has no ball in flight.
    n = 4
    sim = BatchedSim(model, n, "cpu")
    frames = B.robot_frames(sim, index.root_body)
    pos, vel = B.link_points(table, frames)
    i = _point_index(table, "left_hand_collision")
    u = torch.tensor([0.3, 1.0, 0.0]) / math.hypot(0.3, 1.0)
    ball_pos = pos[:, i] + torch.tensor([[0.3], [0.4], [0.6], [0.3]]) * u
    ball_vel = -torch.tensor([[6.0], [4.0], [3.0], [6.0]]) * u
    gate = torch.tensor([True, True, True, False])
    q = sim.qpos[:, index.joint_qpos]
    q_target = q + 0.05 * torch.randn(n, g1.NUM_JOINTS, generator=torch.Generator().manual_seed(5))
    out = B.joint_cbf(table, frames, pos, vel, ball_pos, ball_vel, sim.ball_radius, gate, q, q_target,
                      sim.control_dt)
    assert out.jacobian.shape == (n, 3, 29) and out.eta.shape == (n, 29) and out.h.shape == (n, table.num_points)
    slack = (out.eta * out.v_star).sum(-1) - out.b
    print("joint-CBF: i*", [table.geom_names[k] for k in out.point.tolist()],
          "T", [round(x, 3) for x in out.time_to_contact.tolist()], "δ", [round(x, 3) for x in out.delta.tolist()],
          "acting", out.acting.tolist(), "r_correction", [round(x, 3) for x in out.r_correction.tolist()],
          f"max ηᵀv*−b in the gate {slack[gate].max():.1e}")
    assert (slack[gate] <= 1e-5 * (out.eta.norm(dim=-1) * out.v_star.norm(dim=-1))[gate]).all()
    assert (out.b[:3] < 0).all() and out.acting[:3].all()  # closing fast: even standing still violates
    assert torch.allclose(out.target, q + out.v_star * sim.control_dt, atol=1e-5)
    assert (out.r_correction <= 0).all() and (out.r_buffer <= 0).all()
    # no ball in flight: nothing acts, the target is the policy's, the shaping terms are 0
    assert not out.acting[3] and torch.equal(out.v_star[3], out.v_des[3])
    assert torch.equal(out.target[3], q_target[3])
    assert out.r_correction[3] == 0 and out.r_buffer[3] == 0
    expected = -(B.SAFE_DISTANCE - out.h_min[:3]).clamp_min(0).square()
    assert torch.equal(out.r_buffer[:3], expected) and (out.r_buffer[:3] < 0).any()
    assert torch.allclose(out.r_correction, -(out.v_star - out.v_des).square().sum(-1) / 29)
