"""Contact-sheet previews of a clip: a stick figure at a few frames, front and side view, with OpenCV.

The figure is drawn from the clip's body positions alone (each body joined to its parent in the
project's model, the head as a circle over the torso, the foot collision capsules as soles, green
while in contact). This module only draws; it must not change clips.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pacman_rl.motions.clip import MotionClip, body_index, quat_to_matrix, robot_body_names, robot_index, robot_model
from pacman_rl.motions.plausibility import CONTACT_HEIGHT, foot_capsules, foot_heights
from pacman_rl.robot import g1

PIXELS_PER_M = 170.0
PANEL_HEIGHT = 250
"""Height of one view of one frame, px (its width covers the clip's travel plus ``PANEL_MARGIN``)."""
PANEL_MARGIN = 0.75
"""Room around the pelvis path in a panel, m."""
HEAD_OFFSET = (0.0, 0.0, 0.43)
"""Head centre in the torso frame, m (the head collision sphere)."""
HEAD_RADIUS = 0.06
NECK_OFFSET = (0.0, 0.0, 0.30)
"""Top of the spine in the torso frame, m: the arms hang from it in the drawing."""
_BG, _FLOOR, _TEXT = (250, 250, 250), (150, 150, 150), (40, 40, 40)
_LEFT, _RIGHT, _CENTRE, _CONTACT = (200, 110, 30), (40, 50, 210), (70, 70, 70), (40, 160, 40)


def _skeleton() -> list[tuple[int, int]]:
    """(parent, child) pairs along the clip's body axis."""
    m = robot_model()
    bodies = list(robot_index().robot_bodies)
    return [(bodies.index(m.body_parentid[b]), i) for i, b in enumerate(bodies) if m.body_parentid[b] in bodies]


def _colour(name: str) -> tuple[int, int, int]:
    return _LEFT if name.startswith("left_") else _RIGHT if name.startswith("right_") else _CENTRE


def _panel(points_w: dict, centre_u: float, view: str, w: int) -> np.ndarray:
    """One view: ``view`` 'front' (seen from +x: screen right = +y) or 'side' (seen from −y: screen right = +x)."""
    h = PANEL_HEIGHT
    img = np.full((h, w, 3), _BG, dtype=np.uint8)
    floor_v = h - 18
    axis, depth_axis, depth_sign = (1, 0, 1.0) if view == "front" else (0, 1, -1.0)  # far strokes first

    def px(p):
        return (int(round(w / 2 + (p[axis] - centre_u) * PIXELS_PER_M)), int(round(floor_v - p[2] * PIXELS_PER_M)))

    cv2.line(img, (0, floor_v), (w, floor_v), _FLOOR, 1, cv2.LINE_AA)
    strokes = []  # (depth, kind, data): far first
    for a, b, colour, width in points_w["segments"]:
        strokes.append((depth_sign * 0.5 * (a[depth_axis] + b[depth_axis]), "line", (px(a), px(b), colour, width)))
    for pts, contact, colour in points_w["soles"]:
        strokes.append((depth_sign * pts[:, depth_axis].mean(), "sole", (pts, contact, colour)))
    for _, kind, data in sorted(strokes, key=lambda s: s[0]):
        if kind == "line":
            p0, p1, colour, width = data
            cv2.line(img, p0, p1, colour, width, cv2.LINE_AA)
            cv2.circle(img, p1, 2, colour, -1, cv2.LINE_AA)
        else:
            pts, contact, colour = data
            uv = np.array([px(p) for p in pts])
            order = np.argsort(uv[:, 0])
            cv2.line(img, tuple(uv[order[0]]), tuple(uv[order[-1]]), _CONTACT if contact else colour, 3, cv2.LINE_AA)
    head = points_w["head"]
    cv2.circle(img, px(head), int(HEAD_RADIUS * PIXELS_PER_M), _CENTRE, 2, cv2.LINE_AA)
    return img


def key_frames(clip: MotionClip, num_frames: int) -> np.ndarray:
    """``num_frames`` frame indices in time order that show the clip's range of poses.

    Farthest-point sampling from the first frame over joint angles, base height and the
    lowest foot's height (so a crouch's bottom, a lean's extreme and a leap's flight get picked).
    """
    lowest_foot = foot_heights(clip).min(axis=1, keepdims=True)
    pose = np.concatenate([clip.joint_pos, 5.0 * clip.root_pos[:, 2:3], 20.0 * lowest_foot], axis=1)
    chosen = [0]
    dist = np.linalg.norm(pose - pose[0], axis=1)
    for _ in range(min(num_frames, clip.num_frames) - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(pose - pose[nxt], axis=1))
    return np.array(sorted(set(chosen)))


def contact_sheet(clip: MotionClip, num_frames: int = 8) -> np.ndarray:
    """(H, W, 3) BGR image of ``num_frames`` telling frames (``key_frames``), front view above side view."""
    names = robot_body_names()
    edges = _skeleton()
    torso = body_index(g1.TORSO_BODY)
    feet = [body_index(n) for n in g1.FOOT_BODIES]
    caps = foot_capsules()
    contact = foot_heights(clip) < CONTACT_HEIGHT
    pelvis_xy = clip.body_pos_w[:, 0, :2]
    centre = 0.5 * (pelvis_xy.min(axis=0) + pelvis_xy.max(axis=0))  # fixed camera: the clip's travel shows
    travel = float(np.max(pelvis_xy.max(axis=0) - pelvis_xy.min(axis=0)))
    frames = key_frames(clip, num_frames)
    num_frames = len(frames)
    w, h = int(round((travel + PANEL_MARGIN) * PIXELS_PER_M)), PANEL_HEIGHT
    header = 28
    sheet = np.full((header + 2 * h + 6, w * num_frames, 3), _BG, dtype=np.uint8)
    cv2.putText(sheet, f"{clip.name}  {clip.duration:.1f} s @ {clip.fps:g} fps   top: front view   bottom: side view",
                (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _TEXT, 1, cv2.LINE_AA)
    for col, t in enumerate(frames):
        pos = clip.body_pos_w[t]
        rot_torso = quat_to_matrix(clip.body_quat_w[t, torso])
        neck = pos[torso] + rot_torso @ np.array(NECK_OFFSET)
        segments = [(neck if a == torso else pos[a], pos[b], _colour(names[b]),
                     3 if names[b].startswith(("left_", "right_")) else 4) for a, b in edges]
        segments.append((pos[torso], neck, _CENTRE, 4))
        soles = []
        for k, b in enumerate(feet):
            rot = quat_to_matrix(clip.body_quat_w[t, b])
            ends = np.concatenate([caps[k].center_b + caps[k].axis_b * caps[k].half_length[:, None],
                                   caps[k].center_b - caps[k].axis_b * caps[k].half_length[:, None]])
            pts = pos[b] + ends @ rot.T
            pts[:, 2] -= caps[k].radius.mean()
            soles.append((pts, bool(contact[t, k]), _colour(names[b])))
        drawing = {"segments": segments, "soles": soles, "head": pos[torso] + rot_torso @ np.array(HEAD_OFFSET)}
        for row, (view, c) in enumerate((("front", centre[1]), ("side", centre[0]))):
            panel = _panel(drawing, c, view, w)
            y0 = header + row * (h + 6)
            sheet[y0:y0 + h, col * w:(col + 1) * w] = panel
        cv2.putText(sheet, f"t={t / clip.fps:.2f}s", (col * w + 6, header + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    _TEXT, 1, cv2.LINE_AA)
        if col:
            cv2.line(sheet, (col * w, header), (col * w, sheet.shape[0]), (220, 220, 220), 1)
    return sheet


def write_preview(clip: MotionClip, path: str | Path, num_frames: int = 8) -> Path:
    """Write the contact sheet of ``clip`` as a PNG and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), contact_sheet(clip, num_frames), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write preview {path}")
    return path
