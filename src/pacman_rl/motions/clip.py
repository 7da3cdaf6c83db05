"""The motion clip: the native ``.npz`` format (SPEC §9), its validation, resampling, FK and velocities.

A clip is a sequence of G1 states at a fixed frame rate: the floating base (pelvis) pose, the 29
joint angles in policy order (``g1.JOINT_NAMES``), and the world pose and velocity of every robot
body of the project's model (``sim.scene.build_model``) in MJCF depth-first order: the 30 bodies
``pelvis, left_hip_pitch_link, …, right_wrist_yaw_link`` (world and the ball excluded; see
``robot_body_names()``). Arrays on file are float32 on binary grids (``STORAGE_GRID_BITS``),
quaternions ``w x y z``, velocities in the world frame (angular velocity is the world-frame ω,
linear velocity that of the body origin).

This module owns the format and the per-clip numerics (NumPy + CPU MuJoCo for forward
kinematics). It must not know how clips are made (``generate``, ``importers``) or used
(``features``); it never touches torch.
"""

from __future__ import annotations

import functools
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from pacman_rl.robot import g1
from pacman_rl.sim.scene import SceneIndex, build_model

CONTROL_FPS = 50.0
"""The control rate of the environment, Hz: clips are resampled to it for AMP."""
QUAT_NORM_TOL = 1e-3
"""A stored quaternion whose norm differs from 1 by more than this is rejected."""

STORAGE_GRID_BITS = {
    "root_pos": 16, "body_pos_w": 16,  # 2⁻¹⁶ m ≈ 15 µm
    "root_quat": 19, "body_quat_w": 19,  # 2⁻¹⁹ ≈ 1.9e-6
    "joint_pos": 20,  # 2⁻²⁰ rad ≈ 1e-6 rad
    "joint_vel": 10, "body_lin_vel_w": 10, "body_ang_vel_w": 10,  # 2⁻¹⁰ ≈ 1e-3 (m or rad)/s
}
"""``save`` rounds each field to a multiple of 2^−bits (exact in float32, so deflate finds the
zero low bits: files shrink to about half). The errors (half a step) are far below what FK,
finite differences or the AMP features resolve. Loading renormalises the quaternions."""

BODY_FIELDS = ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w")
ARRAY_FIELDS = ("root_pos", "root_quat", "joint_pos", "joint_vel", *BODY_FIELDS)


class ClipError(ValueError):
    """A malformed clip: the message is one line naming the file and the field."""

    def __init__(self, source: str, problem: str):
        super().__init__(f"{source}: {problem}".replace("\n", " "))


# ---------------------------------------------------------------------------- the model


@functools.cache
def robot_model() -> mujoco.MjModel:
    """The project's compiled G1 scene (built once per process; FK runs on it)."""
    return build_model()


@functools.cache
def robot_index() -> SceneIndex:
    """Addresses into the project's model (built once per process)."""
    return SceneIndex.from_model(robot_model())


@functools.cache
def robot_body_names() -> tuple[str, ...]:
    """Names of the clip's bodies: the model's robot bodies in MJCF depth-first order, pelvis first."""
    m = robot_model()
    return tuple(m.body(int(b)).name for b in robot_index().robot_bodies)


def body_index(name: str) -> int:
    """Index of body ``name`` along a clip's body axis."""
    names = robot_body_names()
    if name not in names:
        raise KeyError(f"no robot body {name!r} (bodies: {', '.join(names)})")
    return names.index(name)


# ---------------------------------------------------------------------------- quaternions (w x y z)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (…, 4) quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse of a unit quaternion) of (…, 4)."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """(…, 4) unit quaternions → (…, 3) rotation vectors (axis × angle, angle ≤ π)."""
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)  # small-angle limit: 2 v
    return v * scale


def quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    """(…, 3) rotation vectors → (…, 4) unit quaternions."""
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    k = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-12), 0.5)
    return np.concatenate([np.cos(half), r * k], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(…, 4) unit quaternions → (…, 3, 3) rotation matrices (body → world)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(*q.shape[:-1], 3, 3)


def quat_from_euler_xyz(angles: np.ndarray, intrinsic: bool = False) -> np.ndarray:
    """(…, 3) Euler angles (rx, ry, rz), rad → (…, 4) quaternions.

    ``intrinsic=False`` (default): rotations about the fixed world axes x, then y, then z, i.e.
    R = Rz(rz) Ry(ry) Rx(rx) (roll, pitch, yaw). ``intrinsic=True``: about the moving axes x, y', z'',
    i.e. R = Rx(rx) Ry(ry) Rz(rz).
    """
    angles = np.asarray(angles, dtype=np.float64)
    half = 0.5 * angles
    c, s = np.cos(half), np.sin(half)
    zero = np.zeros_like(half[..., 0])
    qx = np.stack([c[..., 0], s[..., 0], zero, zero], axis=-1)
    qy = np.stack([c[..., 1], zero, s[..., 1], zero], axis=-1)
    qz = np.stack([c[..., 2], zero, zero, s[..., 2]], axis=-1)
    return quat_mul(qx, quat_mul(qy, qz)) if intrinsic else quat_mul(qz, quat_mul(qy, qx))


def quat_to_euler_xyz(q: np.ndarray, intrinsic: bool = False) -> np.ndarray:
    """Inverse of ``quat_from_euler_xyz``: (…, 4) → (…, 3) angles, the middle one in [−π/2, π/2]."""
    r = quat_to_matrix(np.asarray(q, dtype=np.float64))
    if intrinsic:  # R = Rx Ry Rz: r02 = sin ry
        ry = np.arcsin(np.clip(r[..., 0, 2], -1.0, 1.0))
        rx = np.arctan2(-r[..., 1, 2], r[..., 2, 2])
        rz = np.arctan2(-r[..., 0, 1], r[..., 0, 0])
    else:  # R = Rz Ry Rx: r20 = −sin ry
        ry = np.arcsin(np.clip(-r[..., 2, 0], -1.0, 1.0))
        rx = np.arctan2(r[..., 2, 1], r[..., 2, 2])
        rz = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([rx, ry, rz], axis=-1)


def quat_slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation (shortest arc) between (…, 4) quaternions at fractions ``u`` (…)."""
    u = np.asarray(u, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-8
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - u, np.sin((1.0 - u) * theta) / safe)
    w1 = np.where(near, u, np.sin(u * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def quat_continuous(q: np.ndarray) -> np.ndarray:
    """(T, …, 4) quaternion sequence with signs flipped so consecutive frames lie on one hemisphere."""
    q = np.array(q, dtype=np.float64)
    for t in range(1, len(q)):
        flip = np.sum(q[t] * q[t - 1], axis=-1, keepdims=True) < 0
        q[t] = np.where(flip, -q[t], q[t])
    return q


# ---------------------------------------------------------------------------- velocities


def finite_difference(x: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative of (T, …) samples spaced ``dt``: central differences, one-sided at the ends."""
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=0, edge_order=1)


def angular_velocity_w(quat: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity (T, …, 3) of a (T, …, 4) orientation sequence (central differences)."""
    q = quat_continuous(quat)
    if len(q) < 2:
        return np.zeros((*q.shape[:-1], 3))
    omega = np.empty((*q.shape[:-1], 3))
    omega[1:-1] = quat_to_rotvec(quat_mul(q[2:], quat_conj(q[:-2]))) / (2.0 * dt)
    omega[0] = quat_to_rotvec(quat_mul(q[1], quat_conj(q[0]))) / dt
    omega[-1] = quat_to_rotvec(quat_mul(q[-1], quat_conj(q[-2]))) / dt
    return omega


# ---------------------------------------------------------------------------- forward kinematics


def forward_kinematics(root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray,
                       model: mujoco.MjModel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World poses of the robot bodies from the base pose and joint angles, on the project's G1 model.

    root_pos (T, 3), root_quat (T, 4, w x y z), joint_pos (T, 29) → body_pos_w (T, 30, 3),
    body_quat_w (T, 30, 4), bodies in ``robot_body_names()`` order.
    """
    m = model or robot_model()
    ix = robot_index() if model is None else SceneIndex.from_model(m)
    d = mujoco.MjData(m)
    bodies = ix.robot_bodies
    n = len(joint_pos)
    pos = np.empty((n, len(bodies), 3))
    quat = np.empty((n, len(bodies), 4))
    for t in range(n):
        d.qpos[ix.root_qpos] = np.concatenate([root_pos[t], root_quat[t] / np.linalg.norm(root_quat[t])])
        d.qpos[ix.joint_qpos] = joint_pos[t]
        mujoco.mj_kinematics(m, d)
        pos[t] = d.xpos[bodies]
        quat[t] = d.xquat[bodies]
    return pos, quat


# ---------------------------------------------------------------------------- the clip


@dataclass(eq=False)
class MotionClip:
    """One reference motion at a fixed frame rate (arrays float64 in memory, float32 on file)."""

    fps: float
    """Frame rate, Hz."""
    root_pos: np.ndarray
    """(T, 3) pelvis (floating base) position, world, m."""
    root_quat: np.ndarray
    """(T, 4) pelvis orientation, w x y z."""
    joint_pos: np.ndarray
    """(T, 29) joint angles, rad, ``g1.JOINT_NAMES`` order."""
    joint_vel: np.ndarray
    """(T, 29) joint velocities, rad/s."""
    body_pos_w: np.ndarray
    """(T, 30, 3) body origin positions, world, m (``robot_body_names()`` order)."""
    body_quat_w: np.ndarray
    """(T, 30, 4) body orientations, w x y z."""
    body_lin_vel_w: np.ndarray
    """(T, 30, 3) body origin linear velocities, world, m/s."""
    body_ang_vel_w: np.ndarray
    """(T, 30, 3) body angular velocities, world, rad/s."""
    name: str = ""
    """Where the clip came from (file stem or generator name), used in messages."""

    # ------------------------------------------------------------------ basic facts

    @property
    def num_frames(self) -> int:
        return len(self.joint_pos)

    @property
    def dt(self) -> float:
        return 1.0 / self.fps

    @property
    def duration(self) -> float:
        """Time from the first to the last frame, s."""
        return (self.num_frames - 1) / self.fps

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_joint_trajectory(cls, fps: float, root_pos: np.ndarray, root_quat: np.ndarray,
                              joint_pos: np.ndarray, name: str = "") -> MotionClip:
        """A complete clip from base pose + joint angles: bodies by FK, velocities by finite differences."""
        root_pos = np.asarray(root_pos, dtype=np.float64)
        root_quat = quat_continuous(np.asarray(root_quat, dtype=np.float64))
        root_quat = root_quat / np.linalg.norm(root_quat, axis=-1, keepdims=True)
        joint_pos = np.asarray(joint_pos, dtype=np.float64)
        body_pos, body_quat = forward_kinematics(root_pos, root_quat, joint_pos)
        dt = 1.0 / fps
        return cls(fps=float(fps), root_pos=root_pos, root_quat=root_quat, joint_pos=joint_pos,
                   joint_vel=finite_difference(joint_pos, dt), body_pos_w=body_pos, body_quat_w=body_quat,
                   body_lin_vel_w=finite_difference(body_pos, dt), body_ang_vel_w=angular_velocity_w(body_quat, dt),
                   name=name)

    def arrays(self, on_grid: bool = True) -> dict[str, np.ndarray]:
        """The fields as written to file: float32 arrays rounded to ``STORAGE_GRID_BITS`` (unless
        ``on_grid`` is False), ``fps`` as a length-1 float64 array, and the body and joint names."""
        out = {"fps": np.array([self.fps], dtype=np.float64)}
        for key in ARRAY_FIELDS:
            value = np.asarray(getattr(self, key), dtype=np.float64)
            if on_grid:
                step = 2.0 ** -STORAGE_GRID_BITS[key]
                value = np.round(value / step) * step
            out[key] = value.astype(np.float32)
        out["body_names"] = np.array(robot_body_names())
        out["joint_names"] = np.array(g1.JOINT_NAMES)
        return out

    def save(self, path: str | Path) -> Path:
        """Write the clip as a compressed ``.npz`` (float32 on ``STORAGE_GRID_BITS``) and return the path."""
        path = Path(path)
        self.validate(str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_npz(path, self.arrays())
        return path

    @classmethod
    def load(cls, path: str | Path) -> MotionClip:
        """Read and validate a clip file; missing velocities (and body arrays) are derived.

        Required: ``fps`` and ``joint_pos``, and either ``root_pos``/``root_quat`` or
        ``body_pos_w``/``body_quat_w`` (the pelvis is body 0, so each gives the other). Missing
        ``joint_vel`` and body velocities are finite differences; missing body poses come from FK.
        """
        path = Path(path)
        src = str(path)
        if not path.is_file():
            raise ClipError(src, "no such clip file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                data = {k: npz[k] for k in npz.files}
        except Exception as err:  # not a zip, truncated, pickled object arrays …
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            raise ClipError(src, f"cannot read as .npz ({first})") from None
        return cls.from_arrays(data, src)

    @classmethod
    def from_arrays(cls, data: dict[str, np.ndarray], source: str = "<clip>") -> MotionClip:
        """A validated clip from a dict of arrays in the file layout (missing parts derived as in ``load``)."""
        fps = _read_fps(data, source)
        joint_pos = _read(data, "joint_pos", source, required=True)
        if joint_pos.ndim != 2:
            raise ClipError(source, f"field 'joint_pos' has shape {joint_pos.shape}, expected (T, {g1.NUM_JOINTS})")
        if joint_pos.shape[1] != g1.NUM_JOINTS:
            raise ClipError(source, f"field 'joint_pos' has {joint_pos.shape[1]} joints per frame, expected "
                                    f"{g1.NUM_JOINTS} (g1.JOINT_NAMES order)")
        n = len(joint_pos)
        if n < 2:
            raise ClipError(source, f"field 'joint_pos' has {n} frame(s), a clip needs at least 2")
        nb = len(robot_body_names())
        arrays = {k: _read(data, k, source) for k in ARRAY_FIELDS if k != "joint_pos"}
        expected = {"root_pos": (n, 3), "root_quat": (n, 4), "joint_vel": (n, g1.NUM_JOINTS),
                    "body_pos_w": (n, nb, 3), "body_quat_w": (n, nb, 4), "body_lin_vel_w": (n, nb, 3),
                    "body_ang_vel_w": (n, nb, 3)}
        for key, arr in arrays.items():
            if arr is not None and arr.shape != expected[key]:
                raise ClipError(source, f"field '{key}' has shape {arr.shape}, expected {expected[key]} "
                                        f"(T={n} frames from joint_pos, {nb} robot bodies)")
        if "body_names" in data:
            names = tuple(str(s) for s in np.asarray(data["body_names"]).reshape(-1))
            if names != robot_body_names():
                raise ClipError(source, "field 'body_names' differs from the project model's robot bodies "
                                        "(MJCF depth-first order, pelvis first)")
        if arrays["root_pos"] is None or arrays["root_quat"] is None:
            if arrays["body_pos_w"] is None or arrays["body_quat_w"] is None:
                missing = "root_pos" if arrays["root_pos"] is None else "root_quat"
                raise ClipError(source, f"missing field '{missing}' "
                                        "(give root_pos/root_quat or body_pos_w/body_quat_w)")
            arrays["root_pos"] = arrays["body_pos_w"][:, 0].copy()
            arrays["root_quat"] = arrays["body_quat_w"][:, 0].copy()
        for key in ("root_quat", "body_quat_w"):
            if arrays[key] is not None:
                _check_unit(arrays[key], key, source)
                arrays[key] = arrays[key] / np.linalg.norm(arrays[key], axis=-1, keepdims=True)  # exactly unit
        dt = 1.0 / fps
        if arrays["body_pos_w"] is None or arrays["body_quat_w"] is None:
            arrays["body_pos_w"], arrays["body_quat_w"] = forward_kinematics(
                arrays["root_pos"], arrays["root_quat"], joint_pos)
        if arrays["joint_vel"] is None:
            arrays["joint_vel"] = finite_difference(joint_pos, dt)
        if arrays["body_lin_vel_w"] is None:
            arrays["body_lin_vel_w"] = finite_difference(arrays["body_pos_w"], dt)
        if arrays["body_ang_vel_w"] is None:
            arrays["body_ang_vel_w"] = angular_velocity_w(arrays["body_quat_w"], dt)
        name = Path(source).stem if source != "<clip>" else ""
        return cls(fps=fps, joint_pos=joint_pos, name=name, **arrays)

    # ------------------------------------------------------------------ checks and transforms

    def validate(self, source: str | None = None) -> None:
        """Raise ``ClipError`` (one line naming ``source`` and the field) if any array is malformed."""
        src = source or self.name or "<clip>"
        self.from_arrays({k: v for k, v in self.arrays(on_grid=False).items() if k != "body_names"}, src)

    def resample(self, fps: float = CONTROL_FPS) -> MotionClip:
        """The clip at ``fps``: linear interpolation of positions, joints and velocities, slerp of quaternions.

        Frames are at k / fps from the first frame (kept) up to the last frame, which is kept when
        the duration is a multiple of 1 / fps (otherwise the clip ends at the last grid time before it).
        """
        if fps <= 0 or not np.isfinite(fps):
            raise ClipError(self.name or "<clip>", f"resample: fps must be > 0, got {fps}")
        if fps == self.fps:
            return replace(self)
        n_out = int(np.floor(self.duration * fps + 1e-6)) + 1
        src_t = np.arange(n_out) / fps * self.fps  # fractional source frame of every output frame
        i0 = np.clip(np.floor(src_t).astype(int), 0, self.num_frames - 1)
        i1 = np.minimum(i0 + 1, self.num_frames - 1)
        u = np.clip(src_t - i0, 0.0, 1.0)

        def lerp(x):
            w = u.reshape(-1, *([1] * (x.ndim - 1)))
            return (1.0 - w) * x[i0] + w * x[i1]

        def slerp(q):
            q = quat_continuous(q)
            uu = np.broadcast_to(u.reshape(-1, *([1] * (q.ndim - 2))), q[i0].shape[:-1])
            return quat_slerp(q[i0], q[i1], uu)

        return MotionClip(fps=float(fps), root_pos=lerp(self.root_pos), root_quat=slerp(self.root_quat),
                          joint_pos=lerp(self.joint_pos), joint_vel=lerp(self.joint_vel),
                          body_pos_w=lerp(self.body_pos_w), body_quat_w=slerp(self.body_quat_w),
                          body_lin_vel_w=lerp(self.body_lin_vel_w), body_ang_vel_w=lerp(self.body_ang_vel_w),
                          name=self.name)

    def with_finite_difference_velocities(self) -> MotionClip:
        """The same poses with every velocity recomputed by finite differences."""
        dt = self.dt
        return replace(self, joint_vel=finite_difference(self.joint_pos, dt),
                       body_lin_vel_w=finite_difference(self.body_pos_w, dt),
                       body_ang_vel_w=angular_velocity_w(self.body_quat_w, dt))

    def with_forward_kinematics(self) -> MotionClip:
        """The same base pose and joints with the body poses recomputed by FK (velocities kept)."""
        pos, quat = forward_kinematics(self.root_pos, self.root_quat, self.joint_pos)
        return replace(self, body_pos_w=pos, body_quat_w=quat)


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` with fixed zip timestamps, so the same arrays give the same bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, value in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def _read(data: dict, key: str, source: str, required: bool = False) -> np.ndarray | None:
    if key not in data:
        if required:
            raise ClipError(source, f"missing field '{key}'")
        return None
    arr = np.asarray(data[key])
    if not np.issubdtype(arr.dtype, np.number):
        raise ClipError(source, f"field '{key}' is not numeric (dtype {arr.dtype})")
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr)
    if bad.any():
        frame = int(np.argwhere(bad)[0][0]) if arr.ndim else 0
        raise ClipError(source, f"field '{key}' has NaN/inf values (first at frame {frame})")
    return arr


def _read_fps(data: dict, source: str) -> float:
    fps = _read(data, "fps", source, required=True)
    if fps.size != 1:
        raise ClipError(source, f"field 'fps' must be a scalar or a length-1 array, got shape {fps.shape}")
    value = float(fps.reshape(-1)[0])
    if value <= 0:
        raise ClipError(source, f"field 'fps' must be > 0, got {value}")
    return value


def _check_unit(q: np.ndarray, key: str, source: str) -> None:
    norm = np.linalg.norm(q, axis=-1).reshape(len(q), -1)  # (T, nq)
    bad = np.abs(norm - 1.0) > QUAT_NORM_TOL
    if bad.any():
        frame, j = (int(i) for i in np.argwhere(bad)[0])
        raise ClipError(source, f"field '{key}' has a non-unit quaternion at frame {frame} (norm {norm[frame, j]:.4f}; "
                                f"w x y z, tolerance {QUAT_NORM_TOL})")
