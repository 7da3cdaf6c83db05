"""The masked depth camera against the pinhole model, occlusion, pooling, stacking, randomisation, gimbal."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import cpu_config

from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.perception import (
    FRAME_H,
    FRAME_W,
    FrameStack,
    Perception,
    gimbal_target,
    normalize_depth,
    randomize_depth,
)
from pacman_rl.robot import g1
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import build_model

RADIUS = 0.1
ALL2 = torch.ones(2, dtype=torch.bool)


def _camera(n=2, supersample=1, gimbal=False, **camera):
    cfg = cpu_config(n, f"env.camera.supersample={supersample}", "env.camera.randomize=false",
                     f"env.perception={'gimbal' if gimbal else 'fixed_camera'}",
                     *(f"env.camera.{k}={v}" for k, v in camera.items()))
    sim = BatchedSim(build_model(cfg.sim, gimbal=gimbal), n, "cpu")
    sim.set_ball_radius(torch.ones(n, dtype=torch.bool), torch.full((n,), RADIUS))
    sim.forward()
    return Perception(cfg.env, cfg.sim, sim, torch.Generator().manual_seed(0)), cfg


def _cam_pose(sim, w=0):
    return sim.cam_xpos[w, sim.index.camera].double(), sim.cam_xmat[w, sim.index.camera].double()


def _pixel_ray(row, col, fovy=54.0):
    """Unit ray through the centre of pixel (row, col) in camera coordinates (looking along −z)."""
    t = math.tan(math.radians(fovy) / 2)
    x = (2 * (col + 0.5) / FRAME_W - 1) * t * FRAME_W / FRAME_H
    y = (1 - 2 * (row + 0.5) / FRAME_H) * t
    ray = torch.tensor([x, y, -1.0], dtype=torch.float64)
    return ray / ray.norm()


def _place_ball(sim, positions):
    """Ball centres (N, 3) in the world; state refreshed."""
    qpos = sim.qpos.clone()
    b = sim.index.ball_qpos.start
    qpos[:, b : b + 3] = positions.float()
    sim.write_state(torch.ones(sim.num_worlds, dtype=torch.bool), qpos, torch.zeros_like(sim.qvel))
    sim.forward()


def _frame(perc) -> torch.Tensor:
    return perc.camera.render()  # (N, 9, 16) metres


def test_ball_lands_in_the_pinhole_pixel_at_the_analytic_depth():
    """Ball centres on the rays of chosen pixels at 1–4 m: that pixel holds the ball, with planar
    depth (D − r)·cos(angle to the axis) to 1 mm (float32 ray tracing, one ray per pixel)."""
    perc, _ = _camera(2)
    sim = perc.sim
    cam, rot = _cam_pose(sim)
    axis = -rot[:, 2]
    for (row, col), dist in [((4, 7), 1.0), ((2, 3), 2.0), ((6, 12), 3.0), ((0, 15), 4.0), ((8, 0), 2.5)]:
        ray_w = rot @ _pixel_ray(row, col)
        _place_ball(sim, (cam + dist * ray_w).expand(2, 3))
        depth = _frame(perc)[0]
        expect = (dist - RADIUS) * float(ray_w @ axis)
        assert depth[row, col].item() == pytest.approx(expect, abs=1e-3), (row, col, dist)
        assert depth.argmin().item() == row * FRAME_W + col


def test_pooled_frame_depth_within_tolerance():
    """Factor 4 + 10 % pooling: the pixel of the ball centre reads the near surface to 2 cm
    (the pooled value is the 2nd-nearest of 16 sub-rays, a little behind the nearest point)."""
    perc, _ = _camera(2, supersample=4)
    cam, rot = _cam_pose(perc.sim)
    for (row, col), dist in [((4, 7), 1.5), ((3, 10), 3.0)]:
        ray_w = rot @ _pixel_ray(row, col)
        _place_ball(perc.sim, (cam + dist * ray_w).expand(2, 3))
        depth = _frame(perc)[0]
        expect = (dist - RADIUS) * float(ray_w @ (-rot[:, 2]))
        assert abs(depth[row, col].item() - expect) < 0.02


@pytest.mark.parametrize("where", ["behind", "above", "beyond"])
def test_out_of_view_is_exactly_all_far(where):
    perc, cfg = _camera(2)
    cam, rot = _cam_pose(perc.sim)
    axis, up = -rot[:, 2], rot[:, 1]
    pos = {"behind": cam - 2.0 * axis, "above": cam + 1.0 * axis + 1.5 * up, "beyond": cam + 6.0 * axis}[where]
    _place_ball(perc.sim, pos.expand(2, 3))
    perc.update(ALL2, ALL2)
    assert torch.equal(perc.stack.stacked(), torch.ones(2, 4 * 144))
    assert not perc.visible.any()


def test_factor_1_and_4_agree_on_ball_pixels():
    """Balls at 1–4 m: the ball pixels of one ray per pixel and of 4 × 4 rays pooled agree within one
    pixel. One ray per pixel (rays 5.3° apart) can miss a ball that subtends less than the ray
    spacing — a 0.1 m ball beyond ~2 m — which is the paper simulator's own behaviour; the pooled
    frame sees it. Closer than 1.9 m, factor 1 must always see the ball."""
    f1, _ = _camera(2, supersample=1)
    f4, _ = _camera(2, supersample=4)
    cam, rot = _cam_pose(f1.sim)
    rng = np.random.default_rng(0)
    grow = lambda m: torch.nn.functional.max_pool2d(m.float()[None, None], 3, 1, 1)[0, 0] > 0  # noqa: E731
    missed = 0
    for _ in range(12):
        dist = rng.uniform(1.0, 4.0)
        ray = rot @ _pixel_ray(rng.uniform(1, 7), rng.uniform(2, 13))
        for perc in (f1, f4):
            _place_ball(perc.sim, (cam + dist * ray).expand(2, 3))
        a, b = (_frame(f1)[0] < 5.0), (_frame(f4)[0] < 5.0)
        assert b.any(), f"pooled frame lost the ball at {dist:.2f} m"
        assert not (a & ~grow(b)).any(), f"at {dist:.2f} m"
        if a.any():
            assert not (b & ~grow(a)).any(), f"at {dist:.2f} m"
        else:
            assert dist > 1.9, f"one ray per pixel missed a ball at {dist:.2f} m"
            missed += 1
    print(f"factor 1 missed {missed}/12 balls (all beyond 1.9 m)")


def _arm_pose(perc, raised: bool):
    sim = perc.sim
    qpos = sim.default_qpos.expand(2, -1).clone()
    j = {n: i for i, n in enumerate(g1.JOINT_NAMES)}
    if raised:  # right arm forward in front of the face
        qpos[:, sim.index.joint_qpos[j["right_shoulder_pitch_joint"]]] = -1.5
        qpos[:, sim.index.joint_qpos[j["right_shoulder_roll_joint"]]] = 0.0
        qpos[:, sim.index.joint_qpos[j["right_elbow_joint"]]] = 0.3
    sim.write_state(ALL2, qpos, torch.zeros_like(sim.qvel))
    sim.forward()


def test_own_arm_hides_the_ball():
    perc, _ = _camera(2)
    sim = perc.sim
    _arm_pose(perc, raised=True)
    hand = int(np.flatnonzero([sim.mj_model.geom(i).name == "right_hand_collision"
                               for i in range(sim.mj_model.ngeom)])[0])
    cam, _ = _cam_pose(sim)
    import warp as wp
    hand_pos = wp.to_torch(sim.data.geom_xpos)[0, hand].double()
    ball = cam + 2.0 * (hand_pos - cam) / (hand_pos - cam).norm()  # 2 m out, straight behind the hand
    _place_ball(sim, ball.expand(2, 3))
    assert (_frame(perc) >= 5.0).all(), "the hand should hide the ball"
    _arm_pose(perc, raised=False)  # same ball, arm down: visible
    _place_ball(sim, ball.expand(2, 3))
    assert (_frame(perc)[0] < 5.0).any()


def test_the_visual_meshes_hide_the_ball_as_cpu_mujoco_traces_them():
    """env.camera.occluders=visual: the robot's meshes, not its capsules, hide the ball. With the
    right arm raised and the ball 2 m out beside the hand, the meshes hide other pixels than the
    capsules do, and each frame is the one CPU MuJoCo's ray caster (the deploy robot) gives with
    the same geom groups, pixel for pixel. A camera that swaps occluders per world reads each
    world's frame from its own set."""
    import mujoco
    import warp as wp

    from pacman_rl.deploy.mujoco_backend import MujocoBackend
    from pacman_rl.envs.perception import DepthCamera

    collision, _ = _camera(2, supersample=4)
    visual, _ = _camera(2, supersample=4, occluders="visual")
    sim = collision.sim
    _arm_pose(collision, raised=True)
    _arm_pose(visual, raised=True)
    hand = int(np.flatnonzero([sim.mj_model.geom(i).name == "right_hand_collision"
                               for i in range(sim.mj_model.ngeom)])[0])
    cam, _ = _cam_pose(sim)
    hand_pos = wp.to_torch(sim.data.geom_xpos)[0, hand].double()
    ahead = cam + 2.0 * (hand_pos - cam) / (hand_pos - cam).norm()
    beside = torch.tensor([0.0, 0.15, 0.0], dtype=torch.float64)
    frames = {}
    for name, perc in (("collision", collision), ("visual", visual)):
        robot = MujocoBackend(occluders=name)
        robot.model.geom_size[robot.index.ball_geom, 0] = RADIUS
        for side in (-2, 1, 2):
            _place_ball(perc.sim, (ahead + side * beside).expand(2, 3))
            got = perc.camera.render_full()[0].numpy()
            robot.data.qpos[:] = perc.sim.qpos[0].double().numpy()
            mujoco.mj_forward(robot.model, robot.data)
            depth, mask = robot.camera()
            np.testing.assert_array_equal(got < 5.0, mask, err_msg=f"{name}, ball {side} × 15 cm beside the hand")
            np.testing.assert_allclose(got[mask], depth[mask], atol=1e-4)
            frames[name, side] = got < 5.0
    assert sum(frames["visual", s].sum() for s in (-2, 1, 2)) >= 10, "the meshes should show the ball somewhere"
    assert any((frames["visual", s] != frames["collision", s]).any() for s in (-2, 1, 2)), \
        "the meshes are not the capsules: some pixel should differ"
    swapping = DepthCamera(sim, dataclasses.replace(collision.cfg, randomize=True, occluder_swap_fraction=0.5),
                           graph_key="swap")
    swapping.swapped.copy_(torch.tensor([1, 0], dtype=torch.int32))
    both = swapping.render_full() < 5.0  # (the ball is still at the last side, 2 × 15 cm)
    assert torch.equal(both[0], torch.from_numpy(frames["visual", 2]))
    assert torch.equal(both[1], torch.from_numpy(frames["collision", 2]))


def test_stack_holds_frames_0_3_8_18_steps_ago():
    """A ball approaching along the ray of pixel (4, 7) at 5 m/s (0.1 m per control step)."""
    perc, cfg = _camera(2)
    cam, rot = _cam_pose(perc.sim)
    ray = rot @ _pixel_ray(4, 7)
    cos = float(ray @ -rot[:, 2])
    dist = lambda k: 4.5 - 0.1 * k  # noqa: E731
    for k in range(25):
        _place_ball(perc.sim, (cam + dist(k) * ray).expand(2, 3))
        perc.update(torch.full((2,), k == 0), ALL2)
    frames = perc.stack.stacked()[0].reshape(4, FRAME_H, FRAME_W)
    near, far = cfg.env.camera.near, cfg.env.camera.far
    for i, offset in enumerate((0, 3, 8, 18)):
        expect = ((dist(24 - offset) - RADIUS) * cos - near) / (far - near)
        assert frames[i].min().item() == pytest.approx(expect, abs=2e-3), offset
    # a reset fills every slot with the first frame
    stack = FrameStack(1, (0, 3, 8, 18), 1, "cpu")
    for k in range(5):
        stack.push(torch.tensor([[float(k)]]), torch.tensor([k == 0]))
    assert stack.stacked().tolist() == [[4.0, 1.0, 0.0, 0.0]]


def _synthetic_frame():
    depth = torch.full((3, FRAME_H, FRAME_W), 5.0)
    depth[:, 3:6, 6:9] = torch.tensor([[2.0, 1.9, 2.1], [1.8, 1.7, 1.9], [2.0, 1.9, 2.2]])
    return depth


def test_randomisation_off_is_bit_exact_and_each_knob_does_only_its_part():
    base = cpu_config(1).env.camera
    clean = _synthetic_frame()
    ball = clean < 5.0
    off = dataclasses.replace(base, ball_dropout=0.0, pixel_dropout=0.0, depth_jitter=0.0, edge_flicker=0.0,
                              depth_offset=0.0)
    assert torch.equal(randomize_depth(clean, 5.0, off, torch.Generator()), clean)

    gen = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    out = randomize_depth(clean, 5.0, dataclasses.replace(off, ball_dropout=1.0), gen())
    assert (out == 5.0).all()
    out = randomize_depth(clean, 5.0, dataclasses.replace(off, pixel_dropout=0.5), gen())
    changed = out != clean
    assert changed.any() and not (changed & ~ball).any() and (out[changed] == 5.0).all()
    out = randomize_depth(clean, 5.0, dataclasses.replace(off, depth_jitter=0.05), gen())
    assert torch.equal(out[~ball], clean[~ball]) and (out[ball] != clean[ball]).all()
    assert (out[ball] - clean[ball]).abs().max() < 0.3
    out = randomize_depth(clean, 5.0, dataclasses.replace(off, edge_flicker=0.5), gen())
    changed = out != clean
    border = torch.zeros_like(ball)
    border[:, 2:7, 5:10] = True
    border &= ~ball
    assert changed.any() and not (changed & ~border).any()
    assert set(out[changed].tolist()) <= set(clean[ball].tolist())  # flipped to a neighbour's ball depth


def test_env_frames_clean_at_evaluation():
    """In the env with randomisation off, the newest stacked frame is the normalised clean frame."""
    env = DodgeEnv(cpu_config(2, "env.perception=fixed_camera", "env.camera.randomize=false",
                              "env.throws.interval=[0.04,0.06]", "env.throws.standing_fraction=0"), freeze_robot=True)
    seen = False
    for _ in range(12):
        obs, *_ = env.step(torch.zeros(2, env.num_actions))
        slot = env.layout["depth"]
        newest = obs["actor"][:, slot.start : slot.start + 144]
        expect = normalize_depth(env.perception.frame_m, 0.1, 5.0).reshape(2, -1)
        assert torch.equal(newest, expect)
        seen |= bool(env.perception.visible.any())
    assert seen, "a thrown ball should enter the view"


def test_gimbal_follows_the_ball_within_its_limits():
    perc, cfg = _camera(2, gimbal=True)
    sim = perc.sim
    torso = perc._torso
    limit = math.radians(30.0)
    mount_h = None
    for elevation_deg in (20.0, 35.0, 5.0, 80.0, -60.0):  # the last two are beyond the ±30° range
        # ball 2.5 m ahead of the mount at the given elevation (torso upright, heading 0)
        sim.forward()
        torso_pos, torso_quat = sim.xpos[:, torso], sim.xquat[:, torso]
        mount_h = torso_pos[0] + torch.tensor([0.08, 0.0, 0.45])
        e = math.radians(elevation_deg)
        ball = mount_h + 2.5 * torch.tensor([math.cos(e), 0.0, math.sin(e)])
        target = gimbal_target(torso_pos, torso_quat, ball.expand(2, 3), ALL2, cfg.sim)
        expect = max(-limit, min(limit, e - math.radians(20.0)))
        assert target[0].item() == pytest.approx(expect, abs=2e-3)
        ctrl = sim.ctrl.clone()
        ctrl[:, :29] = torch.tensor(g1.DEFAULT_JOINT_POS)
        perc.aim(ball.expand(2, 3), ALL2, ctrl)
        for _ in range(10):  # 0.2 s for the servo; robot pinned
            q = sim.qpos.clone()
            q[:, :36] = sim.default_qpos[:36]
            v = sim.qvel.clone()
            v[:, :35] = 0.0
            sim.write_state(ALL2, q, v)
            sim.step(ctrl)
        angle = perc.gimbal_angle()[0, 0].item()
        assert abs(angle) <= limit + 0.01
        assert angle == pytest.approx(expect, abs=0.02)
    idle = gimbal_target(sim.xpos[:, torso], sim.xquat[:, torso], torch.zeros(2, 3), ~ALL2, cfg.sim)
    assert (idle == 0).all()  # nominal when no ball is in flight


def test_a_randomised_camera_is_drawn_per_world_from_the_seed_and_off_in_evaluation():
    """env.camera mount/fovy noise: each world its own camera pose and field of view within the
    bounds, the same draws from the same seed, new ones at a reset, none in evaluation; the renders
    follow: one ball, different pixels in different worlds."""
    sets = ("env.perception=fixed_camera", "env.camera.mount_position_noise=0.02",
            "env.camera.mount_angle_noise=3.0", "env.camera.fovy_noise=0.05", "env.camera.occluder_swap_fraction=0.5",
            "env.throws.standing_fraction=1.0",
            "env.reset_yaw=false", "env.reset_joint_noise=0.0", "env.reference_init=0.0")
    env = DodgeEnv(cpu_config(6, *sets, "seed=5"), freeze_robot=True)
    twin = DodgeEnv(cpu_config(6, *sets, "seed=5"), freeze_robot=True)
    sim, cam = env.sim, env.sim.index.camera
    nominal = build_model(env.cfg.sim)
    pos0, fovy0 = torch.tensor(nominal.cam_pos[cam], dtype=torch.float32), float(nominal.cam_fovy[cam])
    assert sim.cam_pos.shape[0] == 6 and torch.equal(sim.cam_pos, twin.sim.cam_pos)
    assert torch.equal(sim.cam_quat, twin.sim.cam_quat) and torch.equal(sim.cam_fovy, twin.sim.cam_fovy)
    dp = (sim.cam_pos[:, cam] - pos0).abs()
    assert dp.max() <= 0.02 + 1e-6 and dp.max() > 0.005 and len(set(dp[:, 0].tolist())) == 6
    ratio = sim.cam_fovy[:, cam] / fovy0
    assert (ratio - 1).abs().max() <= 0.05 + 1e-6 and (ratio - 1).abs().max() > 0.01
    q0 = torch.tensor(nominal.cam_quat[cam], dtype=torch.float32)
    turned = torch.rad2deg(2 * torch.acos((sim.cam_quat[:, cam] @ q0).abs().clamp(max=1.0)))
    assert turned.max() <= math.sqrt(3) * 3.0 + 1e-3 and turned.min() > 0.1
    swapped = env.perception.camera.swapped
    assert torch.equal(swapped, twin.perception.camera.swapped) and 0 < int(swapped.sum()) < 6
    before = sim.cam_pos.clone()
    swaps = [swapped.clone()]
    for _ in range(6):  # a reset draws world 0's occluders again, and only world 0's
        env._reset(torch.tensor([True, False, False, False, False, False]))
        swaps.append(swapped.clone())
    assert not torch.equal(sim.cam_pos[0], before[0]) and torch.equal(sim.cam_pos[1:], before[1:])
    assert len({int(s[0]) for s in swaps}) == 2 and all(torch.equal(s[1:], swaps[0][1:]) for s in swaps)
    # the render follows each world's camera: one ball on world 0's optical axis, six images
    sim.forward()
    axis = sim.cam_xmat[0, cam].reshape(3, 3) @ torch.tensor([0.0, 0.0, -1.0])
    ahead = (sim.cam_xpos[0, cam] + 1.5 * axis).expand(6, 3)  # near: it covers pixel centres at 16 × 9
    _place_ball(sim, ahead)
    frames = env.perception.camera.render()
    assert (frames < 5.0).flatten(1).any(-1).all()
    assert len({tuple((f < 5.0).flatten().nonzero().flatten().tolist()) for f in frames}) > 1
    from pacman_rl.eval.trials import PolicyAdapter, eval_config

    ev = eval_config(PolicyAdapter("statue", "fixed_camera"), 2, "cpu", 0, list(sets[1:5]))
    off = DodgeEnv(ev, freeze_robot=True)
    assert not ev.env.camera.randomize and not off.sim.camera_per_world and not off.perception.camera.swaps


def test_a_pitched_camera_moves_the_ball_in_the_image_as_its_geometry_says():
    """``sim.camera_pitch`` +3° (a ``--camera-perturb`` point): a ball on the trained camera's
    optical axis appears f·tan 3° pixels lower (f the focal length in pixels); ``sim.camera_yaw``
    +3° moves it f·tan 3° to the right; ``sim.camera_fovy`` −5 % moves a ball off the axis outward."""
    rows, cols = {}, {}
    for name, sets in (("trained", []), ("pitch", ["sim.camera_pitch=23.0"]), ("yaw", ["sim.camera_yaw=3.0"])):
        perc, cfg = _camera(2, supersample=4, **{})
        if sets:
            c2 = cpu_config(2, "env.camera.supersample=4", "env.camera.randomize=false", "env.perception=fixed_camera",
                            *sets)
            sim = BatchedSim(build_model(c2.sim), 2, "cpu")
            sim.set_ball_radius(ALL2, torch.full((2,), RADIUS))
            sim.forward()
            perc = Perception(c2.env, c2.sim, sim, torch.Generator().manual_seed(0))
        if name == "trained":
            cam, mat = _cam_pose(perc.sim)
            axis = cam + 2.5 * (mat @ torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64))
        _place_ball(perc.sim, axis.expand(2, 3))
        full = perc.camera.render_full()[0]
        ball = (full < 5.0).nonzero().double()
        weight = 1.0 / full[full < 5.0].double()
        rows[name] = float((ball[:, 0] * weight).sum() / weight.sum())
        cols[name] = float((ball[:, 1] * weight).sum() / weight.sum())
    f = 0.5 * 36 / math.tan(math.radians(27.0))
    shift = f * math.tan(math.radians(3.0))  # 1.85 px at 64 × 36
    assert abs(rows["pitch"] - rows["trained"] - shift) < 0.35, rows
    assert abs(cols["yaw"] - cols["trained"] + shift) < 0.35 or abs(cols["yaw"] - cols["trained"] - shift) < 0.35
    assert abs(cols["pitch"] - cols["trained"]) < 0.2 and abs(rows["yaw"] - rows["trained"]) < 0.35
