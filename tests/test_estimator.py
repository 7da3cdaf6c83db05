"""The ball-state estimator (``estimator.py``): the measurement on exact synthetic depth images of a
sphere, the Kalman filter on a known noisy parabola with a floor bounce, gating and track logic."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from pacman_rl.config import EstimatorCfg, PerceptionCfg, SimCfg
from pacman_rl.envs.perception import randomize_depth
from pacman_rl.estimator import BallEstimator, CameraModel, in_frame, measure_ball, pixel_rays, project, yaw_rotation

CAMERA = CameraModel(64, 36, SimCfg().camera_fovy)
"""The project's head camera at the deploy MuJoCo robot's resolution (16 × 9 supersampled 4×)."""
FAR = 5.0
DT = 0.02
G = torch.tensor([0.0, 0.0, -9.81], dtype=torch.float64)


def render_sphere(centre_c: torch.Tensor, radius: torch.Tensor, camera: CameraModel = CAMERA) -> torch.Tensor:
    """(N, H, W) planar depth of spheres (N, 3) camera frame, radius (N,): the nearest ray–sphere
    intersection t along each unit ray u, depth t·cos(angle to the axis); FAR where the ray misses."""
    rays = pixel_rays(camera, dtype=torch.float64)  # (P, 3)
    uc = centre_c @ rays.T  # (N, P)
    disc = uc.square() - (centre_c.square().sum(-1, keepdim=True) - radius.unsqueeze(-1).square())
    t = uc - disc.clamp_min(0).sqrt()
    hit = (disc > 0) & (t > 0)
    depth = torch.where(hit, t * -rays[:, 2], torch.full_like(t, FAR))
    return depth.reshape(-1, camera.height, camera.width)


def centres_in_view(n: int, dist_range, gen: torch.Generator, margin: float = 0.8) -> torch.Tensor:
    """(n, 3) camera-frame points at distances in ``dist_range`` on rays spread over ``margin`` of the view."""
    lo, hi = dist_range
    dist = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)
    t = math.tan(math.radians(CAMERA.fovy) / 2)
    x = (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1) * t * CAMERA.width / CAMERA.height * margin
    y = (2 * torch.rand(n, generator=gen, dtype=torch.float64) - 1) * t * margin
    ray = torch.stack([x, y, -torch.ones_like(x)], -1)
    return ray / ray.norm(dim=-1, keepdim=True) * dist.unsqueeze(-1)


def touches_border(depth: torch.Tensor) -> torch.Tensor:
    """(N,) bool: the ball's pixels reach the image's edge (a ball partly out of view)."""
    ball = depth < FAR
    return ball[:, 0].any(-1) | ball[:, -1].any(-1) | ball[:, :, 0].any(-1) | ball[:, :, -1].any(-1)


def split_error(estimate: torch.Tensor, truth: torch.Tensor, origin: torch.Tensor | None = None):
    """(along the camera→ball ray, across it) components of estimate − truth (N, 3)."""
    ray = truth - (0 if origin is None else origin)
    ray = ray / ray.norm(dim=-1, keepdim=True)
    err = estimate - truth
    along = (err * ray).sum(-1)
    return along, (err - along.unsqueeze(-1) * ray).norm(dim=-1)


# ---------------------------------------------------------------------------- the measurement


def test_pixel_rays_are_the_pinhole_model():
    """The top row's rays point half a pixel inside the field of view's edge (tan(fovy/2) − ½/f);
    ``project`` inverts the rays onto the pixel centres."""
    rays = pixel_rays(CAMERA, dtype=torch.float64).reshape(CAMERA.height, CAMERA.width, 3)
    assert torch.allclose(rays.norm(dim=-1), torch.ones(CAMERA.height, CAMERA.width, dtype=torch.float64))
    top = math.degrees(math.atan2(rays[0, 32, 1], -rays[0, 32, 2]))
    expect = math.degrees(math.atan(math.tan(math.radians(CAMERA.fovy) / 2) - 0.5 / CAMERA.focal))
    assert top == pytest.approx(expect, abs=1e-9)
    uv = project(rays, CAMERA)
    cols, rows = torch.meshgrid(torch.arange(CAMERA.width) + 0.5, torch.arange(CAMERA.height) + 0.5, indexing="xy")
    assert torch.allclose(uv[..., 0], cols.double(), atol=1e-9) and torch.allclose(uv[..., 1], rows.double(), atol=1e-9)


def test_sphere_centres_from_exact_depth_images():
    """Exact ray–sphere images of a ball of the nominal radius at known centres 0.7–4 m away over
    the view (wholly in view, at least ``min_pixels``): the centre is recovered to ≤ 4 mm RMS along
    the ray (the radius placed behind the surface; ≤ 3.5 cm for a ball of 2–3 pixels) and to a
    fraction of a pixel across it (the silhouette's pixel sampling)."""
    gen = torch.Generator().manual_seed(0)
    centre = centres_in_view(800, (0.7, 4.0), gen)
    cfg = EstimatorCfg()
    depth = render_sphere(centre, torch.full((800,), cfg.ball_radius, dtype=torch.float64))
    whole = ~touches_border(depth) & ((depth < FAR).flatten(1).sum(-1) >= cfg.min_pixels)
    centre, depth = centre[whole], depth[whole]
    assert len(centre) > 600
    meas = measure_ball(depth, pixel_rays(CAMERA, dtype=torch.float64), CAMERA, cfg)
    assert meas.present.all()
    along, across = split_error(meas.pos_c, centre)
    across_px = across / centre.norm(dim=-1) * CAMERA.focal
    print(f"along: rms {along.pow(2).mean().sqrt():.4f} m, worst {along.abs().max():.4f}; "
          f"across: rms {across_px.pow(2).mean().sqrt():.3f} px, worst {across_px.max():.3f}")
    assert along.abs().max() < 0.035 and along.pow(2).mean().sqrt() < 0.004
    assert across_px.max() < 0.6 and across_px.pow(2).mean().sqrt() < 0.25
    # the naive answer (the visible surface: the median pixel's range on the mean ray) is ~r too near
    rays = pixel_rays(CAMERA, dtype=torch.float64)
    rng = depth.reshape(len(depth), -1) / -rays[:, 2]
    near_side = torch.where(rng < FAR, rng, torch.nan).nanmedian(dim=-1).values
    assert (centre.norm(dim=-1) - near_side).mean() > 0.6 * cfg.ball_radius


def test_depth_is_planar_not_range():
    """Reading the planar depth as range along the ray would put an off-axis ball too far: a ball
    35° off the axis at 2 m measures 2 m (not 2/cos 35°)."""
    d = torch.tensor([[math.sin(math.radians(35)), 0.0, -math.cos(math.radians(35))]], dtype=torch.float64)
    centre = 2.0 * d
    cfg = EstimatorCfg()
    meas = measure_ball(render_sphere(centre, torch.tensor([cfg.ball_radius], dtype=torch.float64)),
                        pixel_rays(CAMERA, dtype=torch.float64), CAMERA, cfg)
    assert meas.pos_c.norm().item() == pytest.approx(2.0, abs=0.01)


def test_the_radius_is_the_configured_one():
    """With a nominal radius off by Δr the centre moves along the ray by Δr where the ray meets the
    silhouette's centre and by more towards its rim (1–1.6 Δr overall): the nominal value is what
    places the centre behind the surface."""
    gen = torch.Generator().manual_seed(1)
    centre = centres_in_view(100, (1.5, 3.0), gen, margin=0.6)
    depth = render_sphere(centre, torch.full((100,), 0.1, dtype=torch.float64))
    rays = pixel_rays(CAMERA, dtype=torch.float64)
    small = measure_ball(depth, rays, CAMERA, EstimatorCfg(ball_radius=0.075))
    exact = measure_ball(depth, rays, CAMERA, EstimatorCfg(ball_radius=0.1))
    shift = (exact.pos_c - small.pos_c).norm(dim=-1)
    assert 0.025 <= shift.mean().item() <= 1.6 * 0.025


def test_outlier_pixels_are_rejected():
    """Flying pixels (mask bleeding onto the background 1.5 m behind, or a speck 1 m in front) are
    dropped by the median range gate: the centre moves by less than 1 cm; without the gate it
    moves by decimetres."""
    gen = torch.Generator().manual_seed(2)
    centre = centres_in_view(50, (1.5, 3.0), gen, margin=0.6)
    cfg = EstimatorCfg()
    depth = render_sphere(centre, torch.full((50,), cfg.ball_radius, dtype=torch.float64))
    rays = pixel_rays(CAMERA, dtype=torch.float64)
    clean = measure_ball(depth, rays, CAMERA, cfg)
    dirty = depth.clone().reshape(50, -1)
    ball = dirty < FAR
    for i in range(50):
        off = (~ball[i]).nonzero().squeeze(-1)
        closeness = rays[off] @ (centre[i] / centre[i].norm())
        rim = off[closeness.argsort(descending=True)[:2]]  # the two background pixels nearest the ball
        dirty[i, rim] = (centre[i].norm() + 1.5) * -rays[rim, 2]
        speck = off[closeness.argmin()]  # a pixel far across the image, 1 m in front of the ball
        dirty[i, speck] = (centre[i].norm() - 1.0) * -rays[speck, 2]
    dirty = dirty.reshape_as(depth)
    kept = measure_ball(dirty, rays, CAMERA, cfg)
    ungated = measure_ball(dirty, rays, CAMERA, EstimatorCfg(outlier_gate=10.0))
    assert torch.equal(kept.pixels, clean.pixels)
    assert (kept.pos_c - clean.pos_c).norm(dim=-1).max() < 1e-9
    assert (ungated.pos_c - clean.pos_c).norm(dim=-1).max() > 0.1


def test_a_ball_cut_by_the_image_edge_weighs_little():
    """A ball partly out of view (its pixels reach the edge) is measured, but with ``cut_noise``
    added across the ray: its visible part's axis is off the centre."""
    cfg = EstimatorCfg()
    rays = pixel_rays(CAMERA, dtype=torch.float64)
    edge = rays.reshape(CAMERA.height, CAMERA.width, 3)[18, 0]  # the middle row's left-most ray
    centres = torch.stack([2.0 * rays.reshape(CAMERA.height, CAMERA.width, 3)[18, 20], 2.0 * edge])
    depth = render_sphere(centres, torch.full((2,), cfg.ball_radius, dtype=torch.float64))
    assert touches_border(depth).tolist() == [False, True]
    meas = measure_ball(depth, rays, CAMERA, cfg)
    assert meas.present.all()
    bearing = meas.pos_c / meas.pos_c.norm(dim=-1, keepdim=True)
    perp = torch.linalg.cross(bearing, torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64).expand(2, 3))
    perp = perp / perp.norm(dim=-1, keepdim=True)
    across = (perp.unsqueeze(-2) @ meas.cov_c @ perp.unsqueeze(-1)).reshape(-1)
    from_bearing = (meas.pos_c.norm(dim=-1) * cfg.bearing_noise / CAMERA.focal).square()
    assert torch.allclose(across, from_bearing + torch.tensor([0.0, cfg.cut_noise**2], dtype=torch.float64))
    bias = (meas.pos_c[1] - centres[1]).norm()
    assert 0.02 < float(bias) < 2 * cfg.cut_noise  # biased, by less than the noise it is given


def test_nothing_to_measure_in_an_empty_or_far_frame():
    depth = torch.full((3, CAMERA.height, CAMERA.width), FAR, dtype=torch.float64)
    depth[1] = torch.inf
    depth[2, 10, 10] = 0.05  # below the near plane: no return
    meas = measure_ball(depth, pixel_rays(CAMERA, dtype=torch.float64), CAMERA, EstimatorCfg())
    assert not meas.present.any() and (meas.pixels == 0).all()


def test_measurement_noise_matches_its_covariance():
    """Under the training's depth noise (SPEC §7) the measured centre's errors have the spread the
    measurement covariance claims: along the ray within 25 % of its standard deviation, across it
    no larger than it."""
    gen = torch.Generator().manual_seed(3)
    n = 2000
    centre = centres_in_view(n, (1.0, 3.5), gen, margin=0.7)
    cfg = EstimatorCfg()
    clean = render_sphere(centre, torch.full((n,), cfg.ball_radius, dtype=torch.float64))
    depth = randomize_depth(clean, FAR, PerceptionCfg(ball_dropout=0.0), gen)
    meas = measure_ball(depth, pixel_rays(CAMERA, dtype=torch.float64), CAMERA, cfg)
    ok = meas.present
    assert ok.float().mean() > 0.97
    ray = centre / centre.norm(dim=-1, keepdim=True)
    along, across = split_error(meas.pos_c, centre)
    sd_along = (ray.unsqueeze(-2) @ meas.cov_c @ ray.unsqueeze(-1)).reshape(-1).sqrt()
    ratio = (along[ok] / sd_along[ok]).pow(2).mean().sqrt()
    print(f"along error / claimed sd: {ratio:.3f}")
    assert 0.75 < ratio < 1.25
    sd_across = (torch.diagonal(meas.cov_c, dim1=-2, dim2=-1).sum(-1) - sd_along.square()).clamp_min(0).sqrt()
    assert (across[ok] / sd_across[ok]).pow(2).mean().sqrt() < 1.3


def test_deploy_camera_image_gives_the_ball_centre():
    """The deploy MuJoCo robot's head camera (``mj_multiRay``, planar depth, its mask) looking at the
    ball placed at known points: the centre, put in the world with the camera's pose
    (``cam_xpos``, ``cam_xmat``), is the ball's to 2 cm along the ray and 0.4 pixel across it."""
    from pacman_rl.deploy.mujoco_backend import MujocoBackend

    backend = MujocoBackend()
    m, d, ix = backend.model, backend.data, backend.index
    rays = pixel_rays(CameraModel(backend.width, backend.height, float(m.cam_fovy[ix.camera])), dtype=torch.float64)
    cam = CameraModel(backend.width, backend.height, float(m.cam_fovy[ix.camera]))
    cfg = EstimatorCfg(ball_radius=0.1)
    m.geom_size[ix.ball_geom, 0] = 0.1
    b = ix.ball_qpos.start
    for target in ([2.5, 0.3, 1.4], [1.5, -0.6, 1.6], [3.5, 1.0, 2.0], [1.2, 0.2, 1.5]):
        d.qpos[b : b + 3] = target
        mujoco.mj_forward(m, d)
        depth, mask = backend.camera()
        masked = torch.as_tensor(np.where(mask, depth, np.inf)).unsqueeze(0)
        meas = measure_ball(masked, rays, cam, cfg)
        assert bool(meas.present[0]) and not bool(touches_border(masked.clamp(max=FAR))[0]), target
        rot = torch.as_tensor(d.cam_xmat[ix.camera].reshape(3, 3).copy())
        pos_w = torch.as_tensor(d.cam_xpos[ix.camera].copy()) + rot @ meas.pos_c[0]
        along, across = split_error(pos_w.unsqueeze(0), torch.tensor([target], dtype=torch.float64),
                                    torch.as_tensor(d.cam_xpos[ix.camera].copy()))
        dist = float((torch.tensor(target, dtype=torch.float64) - torch.as_tensor(d.cam_xpos[ix.camera].copy())).norm())
        assert abs(float(along)) < 0.02 and float(across) < 0.4 * dist / cam.focal, (target, pos_w)


# ---------------------------------------------------------------------------- the filter


def _static_camera(n: int, pitch_deg: float = -15.0):
    """A camera at (0, 0, 1.2) looking along world +x, pitched by ``pitch_deg`` (negative: down):
    (pos (n, 3), rot (n, 3, 3)), rot = camera → world (columns: camera x, y, z in the world)."""
    p = math.radians(pitch_deg)
    s, c = math.sin(p), math.cos(p)
    x_c, y_c, z_c = [0.0, -1.0, 0.0], [-s, 0.0, c], [-c, 0.0, -s]
    rot = torch.tensor([x_c, y_c, z_c], dtype=torch.float64).T
    return torch.tensor([0.0, 0.0, 1.2], dtype=torch.float64).expand(n, 3), rot.expand(n, 3, 3)


def bouncing_parabola(frames: int, p0, v0, radius: float, restitution: float, keep_xy: float):
    """(frames, 3) position and velocity, world, at DT steps: ballistic, and at the floor
    (centre at ``radius``) an instant bounce (vertical speed × −restitution, horizontal × keep_xy)."""
    pos, vel, out_p, out_v = torch.tensor(p0, dtype=torch.float64), torch.tensor(v0, dtype=torch.float64), [], []
    h = DT / 200
    for _ in range(frames):
        out_p.append(pos.clone())
        out_v.append(vel.clone())
        for _ in range(200):  # fine steps: the bounce instant within 0.1 ms
            vel = vel + G * h
            pos = pos + vel * h
            if pos[2] < radius and vel[2] < 0:
                pos[2] = 2 * radius - pos[2]
                vel = torch.cat([vel[:2] * keep_xy, -restitution * vel[2:]])
    return torch.stack(out_p), torch.stack(out_v)


def _run(est: BallEstimator, truth_p: torch.Tensor, radius: float, noise: PerceptionCfg | None, seed: int = 0):
    """Feed the estimator N noisy renderings of one trajectory (T, 3); return stacked estimates."""
    n = est.num_worlds
    cam_pos, cam_rot = _static_camera(n)
    gen = torch.Generator().manual_seed(seed)
    pos, vel, cov, valid = [], [], [], []
    for p in truth_p:
        centre_c = ((p - cam_pos).unsqueeze(-2) @ cam_rot).squeeze(-2)  # Rᵀ (p − c)
        depth = render_sphere(centre_c, torch.full((n,), radius, dtype=torch.float64))
        if noise is not None:
            depth = randomize_depth(depth, FAR, noise, gen)
        e = est.update(depth, cam_pos, cam_rot)
        pos.append(e.pos_w)
        vel.append(e.vel_w)
        cov.append(e.cov_w)
        valid.append(e.valid)
    return torch.stack(pos, 1), torch.stack(vel, 1), torch.stack(cov, 1), torch.stack(valid, 1)


TRAJ = dict(p0=[3.5, 0.3, 1.5], v0=[-2.5, -0.2, 0.3], radius=0.1, restitution=0.5, keep_xy=0.8)
"""A lob from 3.5 m that lands ≈ 2.1 m ahead of the camera at ≈ 0.57 s and bounces; the truth's
bounce (restitution 0.5, horizontal 0.8) is not the filter's model (0.1, 0.6)."""


def test_filter_converges_on_a_clean_parabola_and_through_the_bounce():
    """Noise-free images (the filter's default noise model): the ballistic model is the truth's
    before the bounce (after 10 frames: position ≤ 3 cm, the ball 2–3.5 m away covering 3–10
    pixels; velocity ≤ 0.35 m/s, ≤ 0.1 m/s by the bounce); the bounce, whose truth is not the filter's
    model, is handled: gated out, the track restarts from the measurements and is back to
    ≤ 3 cm and ≤ 0.35 m/s within 12 frames (0.24 s), moving up while the ball rises."""
    p, v = bouncing_parabola(45, **TRAJ)
    bounce = int((v[1:, 2] > v[:-1, 2] + 1.0).nonzero()[0]) + 1
    assert 25 < bounce < 35
    cam_pos, cam_rot = _static_camera(len(p))
    depth = render_sphere(((p - cam_pos).unsqueeze(-2) @ cam_rot).squeeze(-2),
                          torch.full((len(p),), 0.1, dtype=torch.float64))
    assert not touches_border(depth).any() and (depth < FAR).flatten(1).any(-1).all()  # in view all along
    est = BallEstimator(1, CAMERA, DT, EstimatorCfg(), dtype=torch.float64)
    pos, vel, _, valid = _run(est, p, TRAJ["radius"], None)
    cfg = est.cfg
    assert not valid[0, : cfg.min_frames - 1].any() and valid[0, cfg.min_frames - 1 : bounce].all()
    e_p, e_v = (pos[0] - p).norm(dim=-1), (vel[0] - v).norm(dim=-1)
    print("position error per frame:", [round(x, 3) for x in e_p.tolist()])
    print("velocity error per frame:", [round(x, 2) for x in e_v.tolist()])
    assert e_p[10:bounce].max() < 0.03 and e_v[10:bounce].max() < 0.35 and e_v[bounce - 3 : bounce].max() < 0.1
    assert e_p[bounce + 12 :].max() < 0.03 and e_v[bounce + 12 :].max() < 0.35
    rising = v[bounce + 6 :, 2] > 0.5
    assert rising.any() and (vel[0, bounce + 6 :, 2][rising] > 0).all()


def test_filter_on_a_noisy_parabola_is_consistent_and_beats_one_frame():
    """The training's depth noise (SPEC §7) on 200 renderings of the same bouncing lob: after 10
    frames the filter's position error is below a single frame's measurement error, its velocity
    error below 0.6 m/s RMS before the bounce, and its covariance is honest (normalised estimation
    error squared within [0.3, 3] × its 6 degrees of freedom); the track survives the bounce."""
    p, v = bouncing_parabola(45, **TRAJ)
    bounce = int((v[1:, 2] > v[:-1, 2] + 1.0).nonzero()[0]) + 1
    n = 200
    est = BallEstimator(n, CAMERA, DT, EstimatorCfg(), dtype=torch.float64)
    pos, vel, cov, valid = _run(est, p, TRAJ["radius"], PerceptionCfg(), seed=4)
    window = slice(10, bounce)
    e_p = (pos[:, window] - p[window]).norm(dim=-1)
    e_v = (vel[:, window] - v[window]).norm(dim=-1)
    ok = valid[:, window]
    rms_p, rms_v = e_p[ok].pow(2).mean().sqrt(), e_v[ok].pow(2).mean().sqrt()
    # one frame's own error: the measured centres of the same frames
    single = []
    cam_pos, cam_rot = _static_camera(n)
    gen = torch.Generator().manual_seed(5)
    for k in range(window.start, window.stop):
        centre_c = ((p[k] - cam_pos).unsqueeze(-2) @ cam_rot).squeeze(-2)
        depth = randomize_depth(render_sphere(centre_c, torch.full((n,), 0.1, dtype=torch.float64)), FAR,
                                PerceptionCfg(ball_dropout=0.0), gen)
        m = measure_ball(depth, est.rays_c, CAMERA, est.cfg)
        single.append((cam_pos + (cam_rot @ m.pos_c.unsqueeze(-1)).squeeze(-1) - p[k]).norm(dim=-1)[m.present])
    rms_single = torch.cat(single).pow(2).mean().sqrt()
    err = torch.cat([pos - p, vel - v], -1)[:, window]  # (n, T, 6)
    nees = (err.unsqueeze(-2) @ torch.linalg.inv(cov[:, window]) @ err.unsqueeze(-1)).reshape(n, -1)[ok].mean()
    print(f"filter rms {rms_p:.3f} m, {rms_v:.3f} m/s; one frame {rms_single:.3f} m; NEES {nees:.2f} (6 dof)")
    assert rms_p < 0.75 * rms_single and rms_v < 0.6
    assert 0.3 * 6 < nees < 3 * 6
    assert valid[:, bounce:].float().mean() > 0.9
    late = (pos[:, bounce + 10 :] - p[bounce + 10 :]).norm(dim=-1)[valid[:, bounce + 10 :]]
    assert late.pow(2).mean().sqrt() < 0.15


def test_drag_slows_the_prediction():
    """With drag on, a coasting track (no measurements) slows down; off, it keeps its speed."""
    for k, slower in ((0.0, False), (0.065, True)):
        est = BallEstimator(1, CAMERA, DT, EstimatorCfg(drag=k, max_missed=100), dtype=torch.float64)
        est.x[:] = torch.tensor([[3.0, 0.0, 2.0, -8.0, 0.0, 0.0]], dtype=torch.float64)
        est.active[:] = True
        empty = torch.full((1, CAMERA.height, CAMERA.width), FAR, dtype=torch.float64)
        cam_pos, cam_rot = _static_camera(1)
        for _ in range(10):
            e = est.update(empty, cam_pos, cam_rot)
        assert (abs(float(e.vel_w[0, 0])) < 8.0 - 0.3) == slower
        assert float(e.vel_w[0, 2]) == pytest.approx(-9.81 * 10 * DT, abs=0.1 if slower else 1e-9)


def test_track_start_loss_gating_and_restart():
    """Valid after ``min_frames`` measurements; a measurement far off the prediction is gated out
    (the track coasts); ``max_rejected`` of them in a row restart the track there; frames without
    the ball beyond ``max_missed`` drop it; ``reset`` forgets it."""
    cfg = EstimatorCfg()
    est = BallEstimator(1, CAMERA, DT, cfg, dtype=torch.float64)
    cam_pos, cam_rot = _static_camera(1)
    radius = torch.tensor([0.1], dtype=torch.float64)

    def frame(p_w):
        centre_c = ((torch.tensor([p_w], dtype=torch.float64) - cam_pos).unsqueeze(-2) @ cam_rot).squeeze(-2)
        return est.update(render_sphere(centre_c, radius), cam_pos, cam_rot)

    still = [2.5, 0.2, 1.3]
    flags = []
    for _ in range(cfg.min_frames + 2):
        e = frame(still)
        flags.append(bool(e.valid[0]))
        est.x[0, 3:] = 0.0  # hold it still against gravity: the measurements say so
    assert flags == [False] * (cfg.min_frames - 1) + [True] * 3
    jump = [2.5, -0.8, 1.3]  # 1 m sideways: far outside the gate
    for k in range(cfg.max_rejected):
        e = frame(jump)
        if k < cfg.max_rejected - 1:
            assert bool(e.valid[0]) and not bool(e.measured[0]), k
            assert (e.pos_w[0] - torch.tensor(still, dtype=torch.float64)).norm() < 0.3
    assert bool(e.measured[0]) and not bool(e.valid[0])  # restarted at the new place
    assert (e.pos_w[0] - torch.tensor(jump, dtype=torch.float64)).norm() < 0.05
    empty = torch.full((1, CAMERA.height, CAMERA.width), FAR, dtype=torch.float64)
    for _ in range(cfg.max_missed + 1):
        e = est.update(empty, cam_pos, cam_rot)
    assert not bool(est.active[0]) and not bool(e.valid[0])
    for _ in range(cfg.min_frames):
        frame(still)
    assert bool(est.estimate.valid[0])
    est.reset(torch.tensor([True]))
    assert not bool(est.estimate.valid[0]) and not bool(est.active[0])


def test_batched_worlds_are_independent():
    """N worlds in one call give each world's N = 1 result."""
    p, _ = bouncing_parabola(12, **TRAJ)
    cam_pos, cam_rot = _static_camera(3)
    shifts = torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.5, 0.1], [-0.5, -0.4, 0.0]], dtype=torch.float64)
    many = BallEstimator(3, CAMERA, DT, dtype=torch.float64)
    ones = [BallEstimator(1, CAMERA, DT, dtype=torch.float64) for _ in range(3)]
    for k, pk in enumerate(p):
        centres = ((pk + shifts - cam_pos).unsqueeze(-2) @ cam_rot).squeeze(-2)
        depth = render_sphere(centres, torch.full((3,), 0.1, dtype=torch.float64))
        if k == 5:
            depth[1] = FAR  # world 1 loses the ball for a frame
        e = many.update(depth, cam_pos, cam_rot)
        for i, one in enumerate(ones):
            ei = one.update(depth[i : i + 1], cam_pos[:1], cam_rot[:1])
            assert torch.allclose(e.pos_w[i], ei.pos_w[0], atol=1e-9) and bool(e.valid[i]) == bool(ei.valid[0])


def test_estimate_in_the_base_and_heading_frames():
    """``in_frame``: position and velocity relative to a moving, rotated frame; covariance rotated."""
    est = BallEstimator(1, CAMERA, DT, dtype=torch.float64)
    est.x[:] = torch.tensor([[2.0, 1.0, 1.5, -4.0, 0.0, 1.0]], dtype=torch.float64)
    est.P[:] = torch.diag(torch.tensor([4.0, 1.0, 1.0, 9.0, 1.0, 1.0], dtype=torch.float64))
    e = est._pack(torch.tensor([True]))
    yaw = torch.tensor([math.pi / 2], dtype=torch.float64)
    pos_h, vel_h, cov_h = in_frame(e, torch.tensor([[1.0, 1.0, 0.0]], dtype=torch.float64), yaw_rotation(yaw),
                                   torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64))
    assert torch.allclose(pos_h[0], torch.tensor([0.0, -1.0, 1.5], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(vel_h[0], torch.tensor([-1.0, 4.0, 1.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(torch.diagonal(cov_h[0]), torch.tensor([1.0, 4.0, 1.0, 1.0, 9.0, 1.0], dtype=torch.float64))


def test_the_one_ball_path_gives_the_batched_estimates():
    """``OneBallEstimator`` (numpy, the deploy loop's) and ``BallEstimator`` (torch, batched) on the
    same frames: the training's depth noise on the bouncing lob (outliers, dropouts, the bounce the
    filter gates out), lost frames, a jump that restarts the track, with drag on: the same
    estimate, covariance, validity and acceptance at every frame, to 1e-6. Its sparse input (the
    raw depth, a wall behind the ball, and the ball's mask: the deploy loop's) gives its dense
    input's state exactly."""
    from pacman_rl.estimator import OneBallEstimator

    cfg = EstimatorCfg(drag=0.065)
    batched = BallEstimator(1, CAMERA, DT, cfg, dtype=torch.float64)
    one, dense, sparse = (OneBallEstimator(CAMERA, DT, cfg) for _ in range(3))
    cam_pos, cam_rot = _static_camera(1)
    p, _ = bouncing_parabola(45, **TRAJ)
    path = torch.cat([p, p[-1:].expand(12, 3), torch.tensor([[2.5, 0.2, 1.3]] * 6, dtype=torch.float64),
                      torch.tensor([[2.5, -0.9, 1.3]] * 8, dtype=torch.float64)])
    gen = torch.Generator().manual_seed(3)
    noise = PerceptionCfg()
    checked = valid_frames = 0
    for k, pk in enumerate(path):
        centre_c = ((pk - cam_pos).unsqueeze(-2) @ cam_rot).squeeze(-2)
        depth = randomize_depth(render_sphere(centre_c, torch.full((1,), 0.1, dtype=torch.float64)), FAR, noise, gen)
        if 45 <= k < 57:
            depth[:] = FAR  # the ball gone: the track coasts, then is lost
        e = batched.update(depth, cam_pos, cam_rot)
        one.update(depth[0].numpy(), cam_pos[0].numpy(), cam_rot[0].numpy())
        mask = (depth[0] < FAR).numpy()
        raw = np.where(mask, depth[0].numpy(), 3.0).astype(np.float32)  # float32, as a camera gives
        raw[mask & (np.arange(raw.size).reshape(raw.shape) % 7 == 0)] = np.nan  # mask pixels without a return
        dense.update(np.where(np.isfinite(raw) & mask, raw, np.inf), cam_pos[0].numpy(), cam_rot[0].numpy())
        sparse.update(raw, cam_pos[0].numpy(), cam_rot[0].numpy(), mask=mask)
        assert np.array_equal(sparse.x, dense.x) and np.array_equal(sparse.P, dense.P), k
        assert (sparse.valid, sparse.measured, sparse.measurement.pixels) == (
            dense.valid, dense.measured, dense.measurement.pixels), k
        o = one.estimate
        assert bool(e.valid[0]) == bool(o.valid[0]) and bool(e.measured[0]) == bool(o.measured[0]), k
        for a, b in ((e.pos_w, o.pos_w), (e.vel_w, o.vel_w), (e.cov_w, o.cov_w)):
            assert torch.allclose(a, b, atol=1e-6, rtol=0), (k, a, b)
        checked += 1
        valid_frames += bool(o.valid[0])
    assert checked == len(path) and 30 < valid_frames < len(path)
