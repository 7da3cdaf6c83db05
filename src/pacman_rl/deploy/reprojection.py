"""A real depth camera's ball points, reprojected into the camera the policy was trained with.

Owns the geometry of the robot's camera path: ``CameraMount`` (a camera's pose on a robot link, in
URDF terms) and the shipped mounts (``MOUNTS``), ``Pinhole`` (intrinsics in librealsense's
convention), ``TrainedCamera`` (the policy's head camera from ``policy.json`` at training's pose on
the torso), ``Reprojector`` (3-D points in a real camera's optical frame → the trained camera's
planar-depth image, nearest point per pixel) and ``field_coverage`` (which part of the trained
field of view a real camera can see). Numpy only, vectorised, no Python loop over pixels; it
imports neither an SDK nor a simulator. Deprojecting the real camera's pixels to points is the
SDK's job (``deploy/realsense.py``: librealsense's point cloud), pooling and the gates are the
perception node's (``deploy/perception_node.py``).

Frames: a camera *link* frame is x forward, y left, z up (as a URDF camera link); a camera's
*optical* frame is x right, y down, z forward (librealsense's and OpenCV's). Pixels: librealsense
puts pixel (i, j)'s centre at (i, j) (``u = ppx + fx·x/z``); the trained camera, like training's
renderer, puts it at (i + ½, j + ½) with the principal point at the image centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pacman_rl.robot import g1

OPTICAL_IN_LINK = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""Link ← optical rotation: the optical x (right), y (down), z (forward) axes in link coordinates."""


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) parent ← child rotation of a URDF ``rpy`` (fixed axes: ``Rz(yaw) Ry(pitch) Rx(roll)``), rad."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True)
class CameraMount:
    """Where a camera sits on the robot: its link frame relative to ``parent``, as a URDF fixed joint."""

    name: str
    """What the presets and messages call it."""
    pos: tuple[float, float, float]
    """Origin of the camera's depth frame (a D435i's left imager) in the ``parent`` frame, m."""
    rpy: tuple[float, float, float]
    """URDF roll, pitch, yaw of the camera link relative to ``parent``, rad (pitch > 0 looks down)."""
    parent: str = "torso_link"
    """The robot link the camera is fixed to (the G1's head is rigid on ``torso_link``)."""
    source: str = ""
    """Where the numbers come from, and how sure they are."""

    def rotation(self) -> np.ndarray:
        """(3, 3) parent ← optical frame rotation."""
        return rpy_matrix(*self.rpy) @ OPTICAL_IN_LINK

    def optical_axis(self) -> np.ndarray:
        """(3,) the viewing direction in the parent frame."""
        return self.rotation()[:, 2]

    @classmethod
    def parse(cls, text: str) -> CameraMount:
        """A preset name (``MOUNTS``) or ``x,y,z,roll,pitch,yaw`` (m and degrees, URDF convention, on the
        torso link); one-line ``ValueError`` otherwise."""
        if text in MOUNTS:
            return MOUNTS[text]
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) != 6 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"camera mount {text!r}: expected a preset ({', '.join(MOUNTS)}) or "
                             "x,y,z,roll,pitch,yaw (m, degrees) on the torso link")
        x, y, z, roll, pitch, yaw = values
        return cls("custom", (x, y, z), tuple(math.radians(a) for a in (roll, pitch, yaw)), source=text)


TRAINED_MOUNT = CameraMount("trained", tuple(g1.CAMERA_MOUNT_POS), (0.0, -math.radians(20.0), 0.0),
                            source="SPEC §2 and sim/scene.py: the training camera, 20° up on the torso")
"""The camera the released policies were trained with (its pitch is the policy's ``depth.pitch``)."""

MOUNTS: dict[str, CameraMount] = {
    "g1_head_d435i": CameraMount(
        "g1_head_d435i", (0.0576235, 0.01753, 0.42987), (0.0, 0.8307767239493009, 0.0),
        source="unitree_ros robots/g1_description/g1_29dof_rev_1_0.urdf, fixed joint d435_joint "
               "(torso_link → d435_link): 47.6° down, 17.5 mm left of the midline. The URDF does not say "
               "which imager d435_link is; taken as the depth (left-imager) origin: an estimate to ~2 cm"),
    "d435i_trained_pose": CameraMount(
        "d435i_trained_pose", tuple(g1.CAMERA_MOUNT_POS), (0.0, -math.radians(20.0), 0.0),
        source="a D435i moved onto the trained camera's pose (needs a bracket; not how the G1 ships)"),
    "zed_mini_like": CameraMount(
        "zed_mini_like", (g1.CAMERA_MOUNT_POS[0], g1.CAMERA_MOUNT_POS[1] + 0.0315, g1.CAMERA_MOUNT_POS[2]),
        (0.0, -math.radians(20.0), 0.0),
        source="the paper's head camera (ZED Mini, tilted 20° up) with its left lens, the depth origin, "
               "31.5 mm left of the trained camera's centre (63 mm baseline): an example, not measured"),
}
"""Shipped camera mounts. The default is the G1's own head D435i as Unitree's URDF places it."""


@dataclass(frozen=True)
class Pinhole:
    """A camera's intrinsics in librealsense's convention (pixel (i, j)'s centre at (i, j))."""

    width: int
    """Image width, px."""
    height: int
    """Image height, px."""
    fx: float
    """Horizontal focal length, px."""
    fy: float
    """Vertical focal length, px."""
    ppx: float
    """Principal point's column, px."""
    ppy: float
    """Principal point's row, px."""

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float, vfov_deg: float) -> Pinhole:
        """Nominal intrinsics from a datasheet's fields of view (principal point at the centre)."""
        return cls(width, height, (width / 2) / math.tan(math.radians(hfov_deg) / 2),
                   (height / 2) / math.tan(math.radians(vfov_deg) / 2), (width - 1) / 2, (height - 1) / 2)

    @property
    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) field of view, degrees."""
        h = math.atan((self.ppx + 0.5) / self.fx) + math.atan((self.width - 0.5 - self.ppx) / self.fx)
        v = math.atan((self.ppy + 0.5) / self.fy) + math.atan((self.height - 0.5 - self.ppy) / self.fy)
        return math.degrees(h), math.degrees(v)

    def rays(self) -> np.ndarray:
        """(H, W, 3) rays through the pixel centres with z = 1, optical frame."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        return np.stack([(u - self.ppx) / self.fx, (v - self.ppy) / self.fy, np.ones_like(u)], axis=-1)

    def sees(self, points: np.ndarray, min_z: float = 0.0) -> np.ndarray:
        """(...,) bool: the optical-frame points (..., 3) project inside the image with z > ``min_z``."""
        z = points[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.ppx + self.fx * points[..., 0] / z
            v = self.ppy + self.fy * points[..., 1] / z
        return (z > max(min_z, 1e-9)) & (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)


NOMINAL_D435I_DEPTH = Pinhole.from_fov(848, 480, 87.0, 58.0)
"""A D435i's depth stream at 848 × 480 from the datasheet's 87° × 58° (a unit's own come from the device)."""
NOMINAL_D435I_COLOR = Pinhole.from_fov(848, 480, 69.4, 42.5)
"""Its RGB stream at 848 × 480 (the sensor's 16:9 field, 69.4° × 42.5°); 640 × 480 crops it to ≈ 55° wide."""
NOMINAL_D435I_DEPTH_TO_COLOR = (np.eye(3), np.array([0.015, 0.0, 0.0]))
"""(R, t) colour ← depth: the RGB imager ≈ 15 mm to the depth origin's right, axes parallel (nominal)."""
NOMINAL_ZED_MINI_VGA = Pinhole.from_fov(672, 376, 2 * math.degrees(math.atan(16 / 9 * math.tan(math.radians(28.5)))),
                                        57.0)
"""A ZED-Mini-like camera at VGA: 672 × 376, 57° vertical (the paper's figure), square pixels."""


@dataclass(frozen=True)
class TrainedCamera:
    """The policy's head camera at ``factor`` × its 16 × 9 frame: pose on the torso, pinhole, square pixels."""

    fovy_deg: float
    """Vertical field of view, degrees (``policy.json`` ``depth.fovy``)."""
    pitch_deg: float
    """Optical axis above the torso's x axis, degrees (``depth.pitch``)."""
    width: int
    """Image width, px (16 × the factor)."""
    height: int
    """Image height, px (9 × the factor)."""

    @classmethod
    def from_meta(cls, meta_depth: dict, factor: int) -> TrainedCamera:
        """The camera of ``policy.json["depth"]`` rendered at (9·factor, 16·factor)."""
        return cls(float(meta_depth["fovy"]), float(meta_depth["pitch"]), int(meta_depth.get("width", 16)) * factor,
                   int(meta_depth.get("height", 9)) * factor)

    @property
    def mount(self) -> CameraMount:
        return CameraMount("trained", tuple(g1.CAMERA_MOUNT_POS), (0.0, -math.radians(self.pitch_deg), 0.0),
                           source=TRAINED_MOUNT.source)

    @property
    def focal(self) -> float:
        """Focal length, pixels (both axes)."""
        return (self.height / 2) / math.tan(math.radians(self.fovy_deg) / 2)

    def pinhole(self) -> Pinhole:
        """The same camera in librealsense's pixel convention."""
        return Pinhole(self.width, self.height, self.focal, self.focal, self.width / 2 - 0.5, self.height / 2 - 0.5)

    def scaled(self, k: int) -> TrainedCamera:
        return TrainedCamera(self.fovy_deg, self.pitch_deg, self.width * k, self.height * k)


def relative_pose(mount: CameraMount, to: CameraMount) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)): ``to``'s optical frame ← ``mount``'s optical frame (both on the same link)."""
    if mount.parent != to.parent:
        raise ValueError(f"camera mount {mount.name} is on {mount.parent}, the trained camera on {to.parent}: "
                         "give the mount relative to the same link")
    r_to = to.rotation()
    return r_to.T @ mount.rotation(), r_to.T @ (np.asarray(mount.pos, dtype=np.float64) - np.asarray(to.pos))


class Reprojector:
    """Points in a real camera's optical frame → planar depth image of the trained camera.

    ``mount``: the real camera's depth frame on the robot; ``image_to_depth``: (R, t) depth ← the
    frame the points are given in (identity when they are the depth camera's; the SDK's extrinsics
    when depth was aligned to colour). The output is (H, W) = ``trained``'s size, float32 planar
    depth along the trained optical axis, ``inf`` (no return) where no point lands; where several
    points land in one pixel the nearest wins (a z-buffer). Points behind the trained camera or
    nearer than ``min_depth`` are dropped.
    """

    def __init__(self, mount: CameraMount, trained: TrainedCamera,
                 image_to_depth: tuple[np.ndarray, np.ndarray] | None = None, min_depth: float = 0.01):
        r, t = relative_pose(mount, trained.mount)
        if image_to_depth is not None:
            r_d, t_d = (np.asarray(a, dtype=np.float64) for a in image_to_depth)
            r, t = r @ r_d, r @ t_d + t
        self.rotation, self.translation = r, t
        """trained optical ← given points' frame."""
        self.trained = trained
        self.min_depth = float(min_depth)

    def transform(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) → (N, 3) the points in the trained camera's optical frame."""
        return points @ self.rotation.T.astype(points.dtype) + self.translation.astype(points.dtype)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points, m → (H, W) float32 planar depth, inf where no point lands."""
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"reprojection: points shape {points.shape}, expected (N, 3) metres")
        cam = self.trained
        out = np.full(cam.height * cam.width, np.inf, dtype=np.float32)
        if points.shape[0] == 0:
            return out.reshape(cam.height, cam.width)
        p = self.transform(points.astype(np.float64, copy=False))
        z = p[:, 2]
        ok = np.isfinite(z) & (z > self.min_depth)
        p, z = p[ok], z[ok]
        u = np.floor(cam.width / 2 + cam.focal * p[:, 0] / z)
        v = np.floor(cam.height / 2 + cam.focal * p[:, 1] / z)
        inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        idx = (v[inside] * cam.width + u[inside]).astype(np.int64)
        np.minimum.at(out, idx, z[inside].astype(np.float32))
        return out.reshape(cam.height, cam.width)


def oversample_for(real_focal_px: float, trained: TrainedCamera, limit: int = 4) -> int:
    """How many times finer than ``trained`` to reproject so that a real camera of focal length
    ``real_focal_px`` puts a point in (nearly) every fine pixel: its pixels at most 0.7 of a fine pixel
    apart, clipped to [1, ``limit``]. The perception node then reduces the fine image to the trained
    size by ball coverage (``PerceptionNode.downsample``)."""
    return int(min(limit, max(1, math.floor(0.7 * real_focal_px / trained.focal))))


@dataclass
class Coverage:
    """Which part of the trained field of view a real camera sees, at one planar depth."""

    depth_m: float
    """Planar depth in the trained camera at which the trained rays are tested, m."""
    seen: np.ndarray
    """(H, W) bool over the trained image's pixels: the real camera can see (and segment) that point."""
    fraction: float
    """Share of the trained image's pixels seen."""
    azimuth_deg: tuple[float, float] | None
    """Seen range of horizontal angle along the trained image's middle row, degrees (None: none seen)."""
    elevation_deg: tuple[float, float] | None
    """Seen range of vertical angle along its middle column, degrees above the trained optical axis."""


def field_coverage(trained: TrainedCamera, views: list[tuple[Pinhole, CameraMount, tuple[np.ndarray, np.ndarray]]],
                   depths=(1.0, 2.0, 3.0), min_range: float = 0.3) -> list[Coverage]:
    """For each planar depth: the trained pixels whose centre ray's point every real view sees.

    ``views``: (intrinsics, mount of the depth frame, (R, t) that view ← depth frame) for each image
    the ball must appear in (the depth image, and the RGB image it is segmented in). A point nearer
    than ``min_range`` to a view (along its axis) counts as unseen (a stereo camera's minimum range).
    """
    rays = trained.pinhole().rays()  # (H, W, 3), z = 1
    h, w = rays.shape[:2]
    out = []
    for depth in depths:
        pts_t = rays * depth
        seen = np.ones((h, w), dtype=bool)
        for pinhole, mount, (r_vd, t_vd) in views:
            r, t = relative_pose(trained.mount, mount)  # depth frame ← trained
            p = pts_t @ r.T + t
            p = p @ np.asarray(r_vd).T + np.asarray(t_vd)
            seen &= pinhole.sees(p, min_range)
        mid_r, mid_c = h // 2, w // 2
        az = np.degrees(np.arctan(rays[mid_r, :, 0]))
        el = -np.degrees(np.arctan(rays[:, mid_c, 1]))
        row, col = seen[mid_r], seen[:, mid_c]
        out.append(Coverage(depth, seen, float(seen.mean()),
                            (float(az[row].min()), float(az[row].max())) if row.any() else None,
                            (float(el[col].min()), float(el[col].max())) if col.any() else None))
    return out
