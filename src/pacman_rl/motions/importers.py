"""CSV importers for user-supplied G1 motion (SPEC §9), and the matching writers.

Two layouts, one frame per row, joints in ``g1.JOINT_NAMES`` order (the G1 29-DoF MJCF order):

- ``xyzw``: ``x y z qx qy qz qw`` + 29 joint angles — base position in m, base orientation as a
  scalar-last quaternion, joints in rad (36 columns; retargeted G1 clips of this kind are 30 fps);
- ``g1deg``: ``x y z rx ry rz`` + 29 joint angles — base position in cm, base orientation as
  Euler angles x, y, z in degrees, joints in degrees (35 columns). ``euler="xyz"`` (default)
  reads the angles as rotations about the fixed world axes x, then y, then z
  (R = Rz Ry Rx: roll, pitch, yaw); ``euler="XYZ"`` as intrinsic rotations (R = Rx Ry Rz).

Files have no header (a single non-numeric first line is skipped); commas, semicolons or
whitespace separate the values; blank lines and ``#`` comments are ignored. The frame rate is
not in the file and comes from the caller. Every problem raises ``ClipError`` (one line naming
the file, the line and what is wrong). This module parses and converts; it must not resample
(see ``MotionClip.resample``).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from pacman_rl.motions.clip import ClipError, MotionClip, quat_from_euler_xyz, quat_to_euler_xyz
from pacman_rl.robot import g1

FORMATS = {
    "xyzw": "x y z (m), qx qy qz qw, 29 joint angles (rad)",
    "g1deg": "x y z (cm), Euler rx ry rz (deg), 29 joint angles (deg)",
}
"""The CSV layouts, with what their columns hold."""
EULER_ORDERS = ("xyz", "XYZ")
CSV_QUAT_TOL = 1e-2
"""A CSV quaternion is normalised when its norm is within this of 1, and rejected otherwise."""
_SPLIT = re.compile(r"[,;\s]+")


def _columns(fmt: str) -> int:
    return (7 if fmt == "xyzw" else 6) + g1.NUM_JOINTS


def _check_format(fmt: str, euler: str, source: str) -> None:
    if fmt not in FORMATS:
        raise ClipError(source, f"unknown CSV format {fmt!r} (use one of: {', '.join(FORMATS)})")
    if euler not in EULER_ORDERS:
        raise ClipError(source, f"unknown Euler order {euler!r} (use 'xyz' extrinsic or 'XYZ' intrinsic)")


def read_rows(path: str | Path, columns: int, hint: str = "") -> np.ndarray:
    """(T, columns) float64 values of a headerless numeric CSV (see the module docstring)."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise ClipError(src, "no such CSV file")
    rows = []
    header_skipped = False
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise ClipError(src, f"cannot read ({type(err).__name__})") from None
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        tokens = [t for t in _SPLIT.split(text) if t]
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            if not rows and not header_skipped:
                header_skipped = True  # one header line
                continue
            bad = next(t for t in tokens if not _is_float(t))
            raise ClipError(src, f"line {number}: not a number: {bad!r}") from None
        if len(values) != columns:
            raise ClipError(src, f"line {number}: {len(values)} columns, expected {columns}{hint}")
        rows.append(values)
    if len(rows) < 2:
        raise ClipError(src, f"{len(rows)} frame(s) of data, a clip needs at least 2")
    data = np.array(rows, dtype=np.float64)
    if not np.isfinite(data).all():
        line = int(np.argwhere(~np.isfinite(data))[0][0])
        raise ClipError(src, f"data row {line + 1}: NaN/inf value")
    return data


def _is_float(token: str) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def load_csv(path: str | Path, fmt: str, fps: float = 30.0, euler: str = "xyz") -> MotionClip:
    """A validated clip from a CSV of layout ``fmt`` (``FORMATS``) at ``fps``; bodies by FK, velocities by FD."""
    src = str(path)
    _check_format(fmt, euler, src)
    if not fps > 0:
        raise ClipError(src, f"fps must be > 0, got {fps}")
    data = read_rows(path, _columns(fmt), f" for format {fmt} ({FORMATS[fmt]})")
    if fmt == "xyzw":
        root_pos = data[:, 0:3]
        root_quat = data[:, [6, 3, 4, 5]]  # → w x y z
        norm = np.linalg.norm(root_quat, axis=-1)
        bad = np.abs(norm - 1.0) > CSV_QUAT_TOL
        if bad.any():
            row = int(np.argmax(bad))
            raise ClipError(src, f"data row {row + 1}: base quaternion (qx qy qz qw) has norm {norm[row]:.4f}, "
                                 f"expected 1")
        root_quat = root_quat / norm[:, None]
        joints = data[:, 7:]
    else:
        root_pos = data[:, 0:3] / 100.0
        root_quat = quat_from_euler_xyz(np.radians(data[:, 3:6]), intrinsic=euler == "XYZ")
        joints = np.radians(data[:, 6:])
    clip = MotionClip.from_joint_trajectory(fps, root_pos, root_quat, joints, name=Path(path).stem)
    clip.validate(src)
    return clip


def clip_to_rows(clip: MotionClip, fmt: str, euler: str = "xyz") -> np.ndarray:
    """(T, columns) CSV values of ``clip`` in layout ``fmt`` (the inverse of ``load_csv``)."""
    _check_format(fmt, euler, clip.name or "<clip>")
    if fmt == "xyzw":
        return np.concatenate([clip.root_pos, clip.root_quat[:, [1, 2, 3, 0]], clip.joint_pos], axis=1)
    angles = np.degrees(quat_to_euler_xyz(clip.root_quat, intrinsic=euler == "XYZ"))
    return np.concatenate([clip.root_pos * 100.0, angles, np.degrees(clip.joint_pos)], axis=1)


def write_csv(clip: MotionClip, path: str | Path, fmt: str, euler: str = "xyz", precision: int = 9) -> Path:
    """Write ``clip`` as a headerless comma-separated CSV of layout ``fmt``."""
    path = Path(path)
    np.savetxt(path, clip_to_rows(clip, fmt, euler), delimiter=",", fmt=f"%.{precision}f")
    return path
