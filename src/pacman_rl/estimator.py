"""The ball's state from the robot's own camera: a batched ball-state estimator from masked depth.

Owns, for N worlds at once (the benchmark's env) or N = 1 (the deploy loop), the same code:

- the head camera's pinhole model (``pixel_rays``: one ray through each pixel centre, as MuJoCo's
  renderer and the deploy MuJoCo robot cast them; ``CameraModel``);
- the measurement (``measure_ball``): the ball's 3-D centre from the pixels of a masked depth
  image at camera resolution (before any pooling). Depth is *planar* (along the optical axis, as
  ``envs/perception.py`` and ``deploy/mujoco_backend.py`` define it), so each pixel's range along
  its ray is depth / cos(angle to the axis). Pixels whose range is far from the median are
  outliers. The centre's bearing is the solid-angle-weighted mean of the inlier rays (the axis of
  the ball's silhouette cone); its distance follows from each inlier pixel whose ray hits the nominal
  sphere on that bearing, by exact ray–sphere geometry with the nominal radius (the surface is nearer than the centre),
  and the median of those is taken. The measurement covariance follows the depth noise model of SPEC §7: a coherent
  per-frame depth offset and per-pixel jitter along the ray, the bearing's pixel noise across it;
- the filter (``BallEstimator``): a Kalman filter on a ballistic model (gravity, optional
  quadratic drag) with a floor bounce, Mahalanobis gating, track start (valid after
  ``min_frames`` accepted frames), loss (after ``max_missed`` frames without one) and restart
  (after ``max_rejected`` gated-out measurements in a row);
- the output (``BallEstimate``): position, velocity, their covariance and the validity flag in
  the world frame, and ``in_frame`` to express it relative to a moving frame (the pelvis, its
  heading frame).

Every step is torch work on (N, …) tensors: no Python loop over worlds, no host sync (no
``.item()``, no branching on tensor values), so it runs inside the env's step on CUDA. The camera
pose comes from the caller (the simulator in the env; IMU attitude, joint kinematics and the pose
source on the robot: ``deploy/ball_source.py``). This module must not import warp, mujoco_warp or
mujoco — the robot's computer runs it beside the policy — and knows nothing of policies, throws
or rewards.

Frames: ``_w`` world (z up), ``_c`` camera (MuJoCo's: x right, y up, looking along −z).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from pacman_rl.config import EstimatorCfg

# ---------------------------------------------------------------------------- the camera


def check_reads_ball(perception: str, ball_source: str, barrier_filter: bool, filter_flag: str) -> None:
    """One line when the estimator is asked for where nothing reads the ball: only a state
    policy's ball terms and the +filter (``filter_flag``: the command's flag for it) do."""
    if ball_source == "estimator" and perception != "state" and not barrier_filter:
        raise ValueError(f"--ball-source estimator feeds a state-oracle policy's ball terms and the +filter: this "
                         f"{perception} policy without {filter_flag} reads neither")


class CameraModel(NamedTuple):
    """A pinhole camera of square pixels, principal point at the image centre (MuJoCo's)."""

    width: int
    height: int
    fovy: float
    """Vertical field of view, degrees."""

    @property
    def focal(self) -> float:
        """Focal length in pixels: (H / 2) / tan(fovy / 2), the same for both axes."""
        return 0.5 * self.height / math.tan(math.radians(self.fovy) / 2)


def pixel_rays(camera: CameraModel, device="cpu", dtype=torch.float32) -> torch.Tensor:
    """(H·W, 3) unit rays through the pixel centres, camera frame, row-major from the top-left.

    Pixel (u, v) (column, row) looks along ((u + ½ − W/2) / f, −(v + ½ − H/2) / f, −1), normalised:
    what ``mujoco_warp``'s renderer and ``MujocoBackend.camera`` cast.
    """
    f = camera.focal
    cols = (torch.arange(camera.width, dtype=torch.float64) + 0.5 - camera.width / 2) / f
    rows = -(torch.arange(camera.height, dtype=torch.float64) + 0.5 - camera.height / 2) / f
    y, x = torch.meshgrid(rows, cols, indexing="ij")
    rays = torch.stack([x, y, -torch.ones_like(x)], dim=-1).reshape(-1, 3)
    return (rays / rays.norm(dim=-1, keepdim=True)).to(device=device, dtype=dtype)


def project(point_c: torch.Tensor, camera: CameraModel) -> torch.Tensor:
    """(…, 3) camera-frame points → (…, 2) pixel coordinates (u, v), continuous (centre of the
    top-left pixel at (0.5, 0.5))."""
    f = camera.focal
    z = -point_c[..., 2]
    return torch.stack([camera.width / 2 + f * point_c[..., 0] / z, camera.height / 2 - f * point_c[..., 1] / z], -1)


def in_view(point_w: torch.Tensor, cam_pos_w: torch.Tensor, cam_rot_w: torch.Tensor, camera: CameraModel,
            radius: torch.Tensor | float = 0.0) -> torch.Tensor:
    """(N,) bool: spheres of ``radius`` (N,) (0: points) centred at ``point_w`` (N, 3) that reach into
    the view of the cameras at ``cam_pos_w`` (N, 3) with orientation ``cam_rot_w`` (N, 3, 3)
    (camera → world, MuJoCo's ``cam_xmat``): in front of the camera and within ``radius`` of each
    of the four side planes of its view (the frustum test: part of the sphere projects inside the
    image; with radius 0, its centre)."""
    p = (cam_rot_w.transpose(-1, -2) @ (point_w - cam_pos_w).unsqueeze(-1)).squeeze(-1)  # (N, 3)
    tx, ty = 0.5 * camera.width / camera.focal, 0.5 * camera.height / camera.focal  # half-extents at depth 1
    ahead = -p[..., 2]
    inside = ahead > 0
    for side, tan in ((p[..., 0], tx), (-p[..., 0], tx), (p[..., 1], ty), (-p[..., 1], ty)):
        inside = inside & ((side - tan * ahead) / math.sqrt(1.0 + tan * tan) <= radius)
    return inside


# ---------------------------------------------------------------------------- the measurement


class Measurement(NamedTuple):
    """The ball's centre seen in one frame, camera frame."""

    pos_c: torch.Tensor
    """(N, 3) centre, m."""
    cov_c: torch.Tensor
    """(N, 3, 3) its covariance, m²."""
    present: torch.Tensor
    """(N,) bool: enough inlier pixels for a measurement (else ``pos_c`` is meaningless)."""
    pixels: torch.Tensor
    """(N,) long: inlier pixels used."""


def _masked_median(values: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """(N, P) values, (N, P) bool → (N,) lower median of the kept values (inf where none)."""
    ordered = torch.where(keep, values, torch.full_like(values, math.inf)).sort(dim=-1).values
    k = ((keep.sum(-1) - 1).clamp(min=0) // 2).unsqueeze(-1)
    return ordered.gather(-1, k).squeeze(-1)


def measure_ball(depth: torch.Tensor, rays_c: torch.Tensor, camera: CameraModel, cfg: EstimatorCfg) -> Measurement:
    """The ball's centre from a masked planar-depth image (N, H, W), m: ball pixels hold their
    depth, every other pixel reads ≥ ``cfg.far`` (or inf, NaN, ≤ ``cfg.near``: no return).

    ``rays_c`` (H·W, 3) from ``pixel_rays(camera)``. The centre lies at distance D along the bearing
    b; a pixel of ray u at angle φ to b whose surface point is at range ρ gives
    D = ρ cos φ + sqrt(r² − ρ² sin² φ) (the far root: the centre is behind the surface). The
    median of those over the inlier pixels is the measured D.
    """
    n = depth.shape[0]
    d = depth.reshape(n, -1)  # (N, P)
    cos_axis = -rays_c[:, 2]  # (P,) cosine of each ray to the optical axis
    seen = torch.isfinite(d) & (d > cfg.near) & (d < cfg.far)
    rng = torch.where(seen, d, torch.zeros_like(d)) / cos_axis  # (N, P) range along each ray
    median_rng = _masked_median(rng, seen)
    inlier = seen & ((rng - median_rng.unsqueeze(-1)).abs() <= cfg.outlier_gate)
    count = inlier.sum(-1)  # (N,)
    # a silhouette cut by the image's edge has its centre off the visible pixels' axis
    grid = inlier.view(n, camera.height, camera.width)
    cut = grid[:, 0].any(-1) | grid[:, -1].any(-1) | grid[:, :, 0].any(-1) | grid[:, :, -1].any(-1)
    present = count >= cfg.min_pixels

    # bearing: pixels sample the image plane evenly; weighting each ray by its pixel's solid angle
    # (∝ cos³ of its angle to the axis) makes the mean ray the axis of the silhouette cone
    weight = inlier.to(rays_c.dtype) * cos_axis.pow(3)  # (N, P)
    bearing = weight @ rays_c  # (N, 3)
    bearing = bearing / bearing.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axis = torch.zeros_like(bearing)
    axis[:, 2] = -1.0  # no measurement: a placeholder bearing, the optical axis
    bearing = torch.where(present.unsqueeze(-1), bearing, axis)

    cos_phi = (bearing @ rays_c.T).clamp(-1.0, 1.0)  # (N, P)
    sin2_phi = 1.0 - cos_phi.square()
    r = cfg.ball_radius
    disc = r * r - rng.square() * sin2_phi  # < 0: the ray misses the nominal sphere on the bearing
    centre_dist = rng * cos_phi + disc.clamp_min(0.0).sqrt()
    # rays that miss it (edge flicker outside the silhouette, the rim of a ball larger than
    # nominal) would pull the median towards the surface: use the rays that hit it, if any
    on_sphere = inlier & (disc >= 0)
    use = torch.where((on_sphere.sum(-1) > 0).unsqueeze(-1), on_sphere, inlier)
    dist = _masked_median(centre_dist, use)
    dist = torch.where(present, dist, torch.ones_like(dist))
    pos_c = dist.unsqueeze(-1) * bearing

    # covariance: along the ray the depth noise (coherent offset + averaged jitter), stretched from
    # planar depth to range; across it the bearing noise at this distance, and for a cut silhouette
    # the bias of its visible part
    cos_b = (-bearing[:, 2]).clamp_min(0.1)
    var_depth = cfg.depth_offset**2 / 3.0 + cfg.depth_jitter**2 / count.clamp_min(1).to(d.dtype)
    var_along = var_depth / cos_b.square()
    var_across = (dist * cfg.bearing_noise / camera.focal).square() + cut.to(d.dtype) * cfg.cut_noise**2
    outer = bearing.unsqueeze(-1) * bearing.unsqueeze(-2)  # (N, 3, 3)
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    cov_c = var_across.view(-1, 1, 1) * (eye - outer) + var_along.view(-1, 1, 1) * outer
    return Measurement(pos_c, cov_c, present, count)


# ---------------------------------------------------------------------------- the estimate


class BallEstimate(NamedTuple):
    """The filter's ball state after a frame, world frame."""

    pos_w: torch.Tensor
    """(N, 3) ball centre, m."""
    vel_w: torch.Tensor
    """(N, 3) ball velocity, m/s."""
    cov_w: torch.Tensor
    """(N, 6, 6) covariance of (position, velocity)."""
    valid: torch.Tensor
    """(N,) bool: a started track (``min_frames`` accepted) that is not lost."""
    measured: torch.Tensor
    """(N,) bool: this frame's measurement was accepted into the track."""


def in_frame(est: BallEstimate, origin_w: torch.Tensor, rot_w: torch.Tensor, origin_vel_w: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The estimate relative to a moving frame: origin (N, 3), orientation ``rot_w`` (N, 3, 3)
    (frame → world), origin velocity (N, 3). Returns (pos (N, 3), vel (N, 3), cov (N, 6, 6)) in that
    frame; the velocity is relative to the origin's (as the state oracle's), not a rotating-frame
    derivative."""
    rot_t = rot_w.transpose(-1, -2)
    pos = (rot_t @ (est.pos_w - origin_w).unsqueeze(-1)).squeeze(-1)
    vel = (rot_t @ (est.vel_w - origin_vel_w).unsqueeze(-1)).squeeze(-1)
    zero = torch.zeros_like(rot_t)
    block = torch.cat([torch.cat([rot_t, zero], -1), torch.cat([zero, rot_t], -1)], -2)  # (N, 6, 6)
    return pos, vel, block @ est.cov_w @ block.transpose(-1, -2)


def yaw_rotation(yaw: torch.Tensor) -> torch.Tensor:
    """(N,) heading → (N, 3, 3) rotation of the heading frame (heading → world)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(*yaw.shape, 3, 3)


# ---------------------------------------------------------------------------- the filter


class BallEstimator:
    """Kalman filter of N balls from N cameras' masked depth, one ``update`` per frame.

    State per world: x = (p, v) world frame, covariance P (6 × 6), and the track's counters
    (accepted frames, frames without a measurement, gated-out measurements in a row). Prediction:
    p ← p + v Δt + ½ a Δt², v ← v + a Δt with a = g (− k‖v‖v with drag; linearised for P),
    process noise of a white acceleration; then the floor: a predicted centre below
    ``floor_height + ball_radius`` is reflected (a bounce: vertical speed × −restitution,
    horizontal × bounce_friction, velocity covariance inflated) or, when slow, rests on it.
    Update: the measured centre (world frame) with its covariance, gated by Mahalanobis distance.
    """

    def __init__(self, num_worlds: int, camera: CameraModel, dt: float, cfg: EstimatorCfg | None = None,
                 device="cpu", dtype=torch.float32):
        self.cfg = cfg or EstimatorCfg()
        self.camera = camera
        self.dt = dt
        self.num_worlds = num_worlds
        f = dict(device=device, dtype=dtype)
        self.rays_c = pixel_rays(camera, device, dtype)  # (H·W, 3)
        self.gravity_w = torch.tensor([0.0, 0.0, -self.cfg.gravity], **f)
        self.x = torch.zeros(num_worlds, 6, **f)
        """(N, 6) position and velocity, world frame."""
        self.P = torch.eye(6, **f).repeat(num_worlds, 1, 1)
        """(N, 6, 6) covariance."""
        self.active = torch.zeros(num_worlds, dtype=torch.bool, device=device)
        """(N,) a track exists (started, not lost)."""
        self.age = torch.zeros(num_worlds, dtype=torch.long, device=device)
        """(N,) accepted measurements since the track started."""
        self.missed = torch.zeros_like(self.age)
        """(N,) frames in a row without an accepted measurement."""
        self.rejected = torch.zeros_like(self.age)
        """(N,) gated-out measurements in a row."""
        self.measurement: Measurement | None = None
        """The last frame's measurement (camera frame), for recordings and tests."""
        self.meas_pos_w = torch.zeros(num_worlds, 3, **f)
        """(N, 3) the last frame's measured centre, world frame (meaningless where not present)."""
        self._eye6 = torch.eye(6, **f)
        self._estimate = self._pack(torch.zeros_like(self.active))

    # ------------------------------------------------------------------ bookkeeping

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Forget the track in the worlds of ``mask`` (N,) bool (all where None)."""
        if mask is None:
            mask = torch.ones_like(self.active)
        self.active.masked_fill_(mask, False)
        for counter in (self.age, self.missed, self.rejected):
            counter.masked_fill_(mask, 0)
        self._estimate = self._pack(self._estimate.measured & ~mask)

    @property
    def estimate(self) -> BallEstimate:
        """The latest estimate (after the last ``update``)."""
        return self._estimate

    def _pack(self, measured: torch.Tensor) -> BallEstimate:
        valid = self.active & (self.age >= self.cfg.min_frames)
        return BallEstimate(self.x[:, :3].clone(), self.x[:, 3:].clone(), self.P.clone(), valid, measured)

    # ------------------------------------------------------------------ model

    def _process_noise(self, dt: float) -> torch.Tensor:
        q = self.cfg.accel_noise**2
        e = torch.eye(3, dtype=self.x.dtype, device=self.x.device)
        top = torch.cat([e * (dt**4 / 4), e * (dt**3 / 2)], -1)
        bottom = torch.cat([e * (dt**3 / 2), e * dt**2], -1)
        return q * torch.cat([top, bottom], -2)  # (6, 6)

    def _predict(self, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        """(x, P) one frame ahead, floor included."""
        cfg = self.cfg
        p, v = self.x[:, :3], self.x[:, 3:]
        e = torch.eye(3, dtype=p.dtype, device=p.device).expand(p.shape[0], 3, 3)
        acc = self.gravity_w.expand_as(v)
        dacc_dv = torch.zeros_like(e)
        if cfg.drag > 0:
            speed = v.norm(dim=-1, keepdim=True)
            acc = acc - cfg.drag * speed * v
            unit = v / speed.clamp_min(1e-6)
            dacc_dv = -cfg.drag * (speed.unsqueeze(-1) * e
                                   + speed.unsqueeze(-1) * unit.unsqueeze(-1) * unit.unsqueeze(-2))
        p_new = p + v * dt + 0.5 * acc * dt * dt
        v_new = v + acc * dt
        F = torch.cat([torch.cat([e + 0.5 * dt * dt * dacc_dv, e * dt + 0.5 * dt * dt * dacc_dv], -1),
                       torch.cat([dt * dacc_dv, e + dt * dacc_dv], -1)], -2)  # (N, 6, 6)
        P = F @ self.P @ F.transpose(-1, -2) + self._process_noise(dt)

        # the floor: a crossing fast enough is a bounce (reflected), a slow one rests on the floor
        floor = cfg.floor_height + cfg.ball_radius
        below = p_new[:, 2] < floor
        bounce = below & (v_new[:, 2] < -cfg.bounce_min_speed)
        z = torch.where(bounce, 2 * floor - p_new[:, 2],
                        torch.where(below, torch.full_like(p_new[:, 2], floor), p_new[:, 2]))
        vz = torch.where(bounce, -cfg.restitution * v_new[:, 2],
                         torch.where(below, v_new[:, 2].clamp_min(0.0), v_new[:, 2]))
        keep_xy = torch.where(bounce, torch.full_like(vz, cfg.bounce_friction), torch.ones_like(vz))
        p_new = torch.cat([p_new[:, :2], z.unsqueeze(-1)], -1)
        v_new = torch.cat([v_new[:, :2] * keep_xy.unsqueeze(-1), vz.unsqueeze(-1)], -1)
        # the bounce's map of the state is diagonal: (1, 1, −1, f, f, −e); its covariance follows,
        # with the velocity's inflated for what the bounce model gets wrong
        one = torch.ones_like(vz)
        jac = torch.stack([one, one, torch.where(bounce, -one, one), keep_xy, keep_xy,
                           torch.where(bounce, -cfg.restitution * one, one)], -1)  # (N, 6)
        P = jac.unsqueeze(-1) * P * jac.unsqueeze(-2)
        inflate = torch.cat([torch.zeros_like(p_new), torch.full_like(v_new, cfg.bounce_vel_std**2)], -1)
        P = P + torch.diag_embed(inflate * bounce.unsqueeze(-1).to(P.dtype))
        return torch.cat([p_new, v_new], -1), P

    # ------------------------------------------------------------------ one frame

    def update(self, depth: torch.Tensor, cam_pos_w: torch.Tensor, cam_rot_w: torch.Tensor,
               dt: float | None = None) -> BallEstimate:
        """Advance one frame: predict by ``dt`` (default: the constructor's), measure the ball in
        ``depth`` (N, H, W) masked planar depth, m, seen from the camera at ``cam_pos_w`` (N, 3) with
        orientation ``cam_rot_w`` (N, 3, 3) (camera → world, columns the camera's x, y, z axes in
        the world: MuJoCo's ``cam_xmat``), update, and return the estimate."""
        cfg = self.cfg
        dt = self.dt if dt is None else dt
        depth = depth.to(self.x.dtype)
        meas = measure_ball(depth, self.rays_c, self.camera, cfg)
        self.measurement = meas
        z_w = cam_pos_w + (cam_rot_w @ meas.pos_c.unsqueeze(-1)).squeeze(-1)  # (N, 3)
        R_w = cam_rot_w @ meas.cov_c @ cam_rot_w.transpose(-1, -2)  # (N, 3, 3)
        self.meas_pos_w = z_w

        x_pred, P_pred = self._predict(dt)
        active = self.active
        x_pred = torch.where(active.unsqueeze(-1), x_pred, self.x)
        P_pred = torch.where(active.view(-1, 1, 1), P_pred, self.P)

        # innovation and gate
        innov = z_w - x_pred[:, :3]  # (N, 3)
        S = P_pred[:, :3, :3] + R_w
        S_inv, _ = torch.linalg.inv_ex(S)  # no error check: no host sync
        mahal2 = (innov.unsqueeze(-2) @ S_inv @ innov.unsqueeze(-1)).reshape(-1)
        accept = active & meas.present & (mahal2 <= cfg.gate**2)
        K = P_pred[:, :, :3] @ S_inv  # (N, 6, 3)
        x_upd = x_pred + (K @ innov.unsqueeze(-1)).squeeze(-1)
        IKH = self._eye6 - torch.cat([K, torch.zeros_like(K)], -1)  # I − K H with H = [I 0]
        P_upd = IKH @ P_pred @ IKH.transpose(-1, -2) + K @ R_w @ K.transpose(-1, -2)  # Joseph form

        # track logic: start where there is none, restart after max_rejected gated-out measurements
        gated_out = active & meas.present & ~accept
        rejected = torch.where(gated_out, self.rejected + 1, torch.zeros_like(self.rejected))
        start = meas.present & (~active | (rejected >= cfg.max_rejected))
        x0 = torch.cat([z_w, torch.zeros_like(z_w)], -1)
        P0 = torch.zeros_like(self.P)
        P0[:, :3, :3] = R_w
        P0[:, 3:, 3:] = torch.eye(3, dtype=P0.dtype, device=P0.device) * cfg.init_vel_std**2

        x = torch.where(accept.unsqueeze(-1), x_upd, x_pred)
        P = torch.where(accept.view(-1, 1, 1), P_upd, P_pred)
        x = torch.where(start.unsqueeze(-1), x0, x)
        P = torch.where(start.view(-1, 1, 1), P0, P)
        P = 0.5 * (P + P.transpose(-1, -2))

        took = accept | start
        age = torch.where(start, torch.ones_like(self.age), self.age + accept.long())
        missed = torch.where(took, torch.zeros_like(self.missed), self.missed + 1)
        alive = (active | start) & (missed <= cfg.max_missed)
        self.x.copy_(x)
        self.P.copy_(P)
        self.active.copy_(alive)
        self.age.copy_(torch.where(alive, age, torch.zeros_like(age)))
        self.missed.copy_(torch.where(alive, missed, torch.zeros_like(missed)))
        self.rejected.copy_(torch.where(start, torch.zeros_like(rejected), rejected))
        self._estimate = self._pack(took)
        return self._estimate


# ---------------------------------------------------------------------------- one ball, no batching


class OneMeasurement(NamedTuple):
    """``Measurement`` of one frame, numpy: centre (3,), covariance (3, 3), present, pixels."""

    pos_c: np.ndarray
    cov_c: np.ndarray
    present: bool
    pixels: int


class OneBallEstimator:
    """``BallEstimator`` for one robot (N = 1), in numpy float64: the same measurement, filter
    and track logic, without torch's per-operation cost on tensors of one world (the deploy loop's
    2 ms budget). It works on the ball pixels only (a few of the image's thousands). The batched
    class stays the reference: the tests run both on recorded frames and require the same estimates
    to 1e-6. ``update`` takes (H, W) depth, (3,) camera position and (3, 3) rotation; the state is
    ``x``, ``P``, ``valid`` (numpy), ``estimate`` the batched class's ``BallEstimate`` with a leading
    dimension of one (torch float64), and ``measurement`` the last frame's ``OneMeasurement``."""

    def __init__(self, camera: CameraModel, dt: float, cfg: EstimatorCfg | None = None):
        self.cfg = cfg or EstimatorCfg()
        self.camera = camera
        self.dt = dt
        self.rays_c = pixel_rays(camera, dtype=torch.float64).numpy()  # (P, 3)
        self.cos_axis = -self.rays_c[:, 2]
        self.gravity_w = np.array([0.0, 0.0, -self.cfg.gravity])
        self.x = np.zeros(6)
        self.P = np.eye(6)
        self.active, self.age, self.missed, self.rejected = False, 0, 0, 0
        self.measured = False
        self.measurement: OneMeasurement | None = None
        self.meas_pos_w = np.zeros(3)
        q = self.cfg.accel_noise**2
        e = np.eye(3)
        self._Q = lambda dt: q * np.block([[e * dt**4 / 4, e * dt**3 / 2], [e * dt**3 / 2, e * dt**2]])  # noqa: E731
        w, h = camera.width, camera.height
        p = np.arange(w * h)
        self._edge = (p < w) | (p >= (h - 1) * w) | (p % w == 0) | (p % w == w - 1)

    def reset(self) -> None:
        """Forget the track."""
        self.active, self.age, self.missed, self.rejected = False, 0, 0, 0
        self.measured = False

    @property
    def valid(self) -> bool:
        return self.active and self.age >= self.cfg.min_frames

    @property
    def estimate(self) -> BallEstimate:
        t = lambda a: torch.from_numpy(np.array(a, dtype=np.float64)).unsqueeze(0)  # noqa: E731
        return BallEstimate(t(self.x[:3]), t(self.x[3:]), t(self.P), torch.tensor([self.valid]),
                            torch.tensor([self.measured]))

    @staticmethod
    def _lower_median(values: np.ndarray) -> float:
        """The lower median of a 1-D array (inf where empty), as ``_masked_median``."""
        if values.size == 0:
            return math.inf
        k = (values.size - 1) // 2
        return float(np.partition(values, k)[k])

    def measure(self, depth, mask=None):
        """``measure_ball`` of one (H, W) image: (pos_c (3,), cov_c (3, 3), present, pixels).
        ``depth``: the masked depth (inf off the ball); or the raw depth with ``mask`` (H, W) bool,
        the ball's pixels: the same measurement, reading only those pixels (a real camera's image
        has tens of thousands, the ball a few hundred)."""
        cfg, cam = self.cfg, self.camera
        if mask is None:
            d = np.asarray(depth, dtype=np.float64).reshape(-1)
            idx = np.arange(d.size)
        else:
            idx = np.flatnonzero(np.asarray(mask).reshape(-1))
            d = np.asarray(depth).reshape(-1)[idx].astype(np.float64)
        with np.errstate(invalid="ignore"):
            on = np.flatnonzero(np.isfinite(d) & (d > cfg.near) & (d < cfg.far))
        idx, d = idx[on], d[on]
        rng = d / self.cos_axis[idx]
        med = self._lower_median(rng)
        keep = np.abs(rng - med) <= cfg.outlier_gate
        idx, rng = idx[keep], rng[keep]
        count = idx.size
        cut = bool(self._edge[idx].any())
        present = count >= cfg.min_pixels
        rays = self.rays_c[idx]
        bearing = (self.cos_axis[idx] ** 3) @ rays
        bearing = bearing / max(float(np.linalg.norm(bearing)), 1e-12)
        if not present:
            bearing = np.array([0.0, 0.0, -1.0])
        cos_phi = np.clip(rays @ bearing, -1.0, 1.0)
        disc = cfg.ball_radius**2 - rng**2 * (1.0 - cos_phi**2)
        centre = rng * cos_phi + np.sqrt(np.maximum(disc, 0.0))
        hits = disc >= 0
        dist = self._lower_median(centre[hits] if hits.any() else centre)
        dist = dist if present else 1.0
        pos_c = dist * bearing
        cos_b = max(-bearing[2], 0.1)
        var_along = (cfg.depth_offset**2 / 3.0 + cfg.depth_jitter**2 / max(count, 1)) / cos_b**2
        var_across = (dist * cfg.bearing_noise / cam.focal) ** 2 + float(cut) * cfg.cut_noise**2
        outer = np.outer(bearing, bearing)
        cov_c = var_across * (np.eye(3) - outer) + var_along * outer
        return pos_c, cov_c, present, count

    def _predict(self, dt: float):
        cfg = self.cfg
        p, v = self.x[:3], self.x[3:]
        e = np.eye(3)
        acc, dacc_dv = self.gravity_w.copy(), np.zeros((3, 3))
        if cfg.drag > 0:
            speed = float(np.linalg.norm(v))
            acc = acc - cfg.drag * speed * v
            unit = v / max(speed, 1e-6)
            dacc_dv = -cfg.drag * (speed * e + speed * np.outer(unit, unit))
        p_new = p + v * dt + 0.5 * acc * dt * dt
        v_new = v + acc * dt
        F = np.block([[e + 0.5 * dt * dt * dacc_dv, e * dt + 0.5 * dt * dt * dacc_dv],
                      [dt * dacc_dv, e + dt * dacc_dv]])
        P = F @ self.P @ F.T + self._Q(dt)
        floor = cfg.floor_height + cfg.ball_radius
        if p_new[2] < floor:
            if v_new[2] < -cfg.bounce_min_speed:  # a bounce: reflected, the velocity's covariance inflated
                p_new[2] = 2 * floor - p_new[2]
                v_new = np.array([v_new[0] * cfg.bounce_friction, v_new[1] * cfg.bounce_friction,
                                  -cfg.restitution * v_new[2]])
                jac = np.array([1.0, 1.0, -1.0, cfg.bounce_friction, cfg.bounce_friction, -cfg.restitution])
                P = jac[:, None] * P * jac[None, :] + np.diag([0, 0, 0] + [cfg.bounce_vel_std**2] * 3)
            else:  # resting on the floor
                p_new[2] = floor
                v_new[2] = max(v_new[2], 0.0)
        return np.concatenate([p_new, v_new]), P

    def update(self, depth, cam_pos_w, cam_rot_w, dt: float | None = None, mask=None) -> None:
        """``BallEstimator.update`` for the one ball: depth (H, W), camera position (3,), rotation
        (3, 3) (``mask``: see ``measure``). The state is in ``x``, ``P``, ``valid`` (numpy);
        ``estimate`` packs it as the batched class's ``BallEstimate`` (torch: read it only where
        needed, it costs more than the update)."""
        cfg = self.cfg
        dt = self.dt if dt is None else dt
        cam_pos_w, cam_rot_w = np.asarray(cam_pos_w, dtype=np.float64), np.asarray(cam_rot_w, dtype=np.float64)
        pos_c, cov_c, present, count = self.measure(depth, mask)
        self.measurement = OneMeasurement(pos_c, cov_c, present, count)
        z = cam_pos_w + cam_rot_w @ pos_c
        R = cam_rot_w @ cov_c @ cam_rot_w.T
        self.meas_pos_w = z
        x_pred, P_pred = self._predict(dt) if self.active else (self.x, self.P)
        accept, start = False, False
        x, P = x_pred, P_pred
        if self.active and present:
            innov = z - x_pred[:3]
            S_inv = np.linalg.inv(P_pred[:3, :3] + R)
            if float(innov @ S_inv @ innov) <= cfg.gate**2:
                accept = True
                K = P_pred[:, :3] @ S_inv
                x = x_pred + K @ innov
                IKH = np.eye(6)
                IKH[:, :3] -= K
                P = IKH @ P_pred @ IKH.T + K @ R @ K.T
        rejected = self.rejected + 1 if (self.active and present and not accept) else 0
        if present and (not self.active or rejected >= cfg.max_rejected):
            start = True
            x = np.concatenate([z, np.zeros(3)])
            P = np.zeros((6, 6))
            P[:3, :3] = R
            P[3:, 3:] = np.eye(3) * cfg.init_vel_std**2
        P = 0.5 * (P + P.T)
        took = accept or start
        age = 1 if start else self.age + int(accept)
        missed = 0 if took else self.missed + 1
        alive = (self.active or start) and missed <= cfg.max_missed
        self.x, self.P = x, P
        self.active = alive
        self.age = age if alive else 0
        self.missed = missed if alive else 0
        self.rejected = 0 if start else rejected
        self.measured = took
