"""Which part of the trained camera's field of view a real camera on a given mount can see.

    python scripts/camera_coverage.py [--fovy 54 --pitch 20] [--depths 0.5 1 2 3]

For each shipped mount (``deploy/reprojection.py`` ``MOUNTS``) and its camera's nominal intrinsics
(a D435i's depth 87° × 58° and RGB 69.4° × 42.5° at 848 × 480, from the datasheet; a ZED-Mini-like
camera at VGA), the share of the trained image (64 × 36 pixel centres, its 54° × 84.5° field) whose
point at that planar depth both the depth image and the RGB image (where the ball is segmented)
contain, at ≥ 0.3 m from the camera; the seen range of horizontal angle along the trained image's
middle row (+ right) and of vertical angle along its middle column (+ up), degrees from the
trained optical axis (its edges are ±42.2° and ±27°); and where the camera's own optical axis
points, relative to the torso's x axis.
A real unit's intrinsics differ from the datasheet's by a few degrees: on the robot,
``pacman-play --camera realsense`` prints the coverage from the camera's own calibration.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pacman_rl.cli import ScriptParser, positive_float, run_script  # noqa: E402
from pacman_rl.deploy.reprojection import (  # noqa: E402
    MOUNTS,
    NOMINAL_D435I_COLOR,
    NOMINAL_D435I_DEPTH,
    NOMINAL_D435I_DEPTH_TO_COLOR,
    NOMINAL_ZED_MINI_VGA,
    TrainedCamera,
    field_coverage,
)

CAMERAS = {
    "g1_head_d435i": ("D435i 848x480", NOMINAL_D435I_DEPTH, NOMINAL_D435I_COLOR, NOMINAL_D435I_DEPTH_TO_COLOR),
    "d435i_trained_pose": ("D435i 848x480", NOMINAL_D435I_DEPTH, NOMINAL_D435I_COLOR, NOMINAL_D435I_DEPTH_TO_COLOR),
    "zed_mini_like": ("ZED-Mini-like 672x376", NOMINAL_ZED_MINI_VGA, NOMINAL_ZED_MINI_VGA,
                      (np.eye(3), np.zeros(3))),
}


def _span(r) -> str:
    return "none" if r is None else f"{r[0]:+.1f}° to {r[1]:+.1f}°"


def _field_of_view(text: str) -> float:
    value = positive_float(text)
    if value >= 180:
        raise argparse.ArgumentTypeError(f"must be below 180 degrees, got {text}")
    return value


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fovy", type=_field_of_view, default=54.0, help="the policy's vertical field of view, degrees")
    ap.add_argument("--pitch", type=float, default=20.0, help="the policy's camera pitch above the torso's x, degrees")
    ap.add_argument("--depths", type=positive_float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    args = ap.parse_args(argv)
    trained = TrainedCamera(args.fovy, args.pitch, 64, 36)
    hfov = 2 * math.degrees(math.atan(16 / 9 * math.tan(math.radians(args.fovy) / 2)))
    print(f"trained camera: {hfov:.1f}° x {args.fovy:g}°, {args.pitch:g}° up at {trained.mount.pos} on the torso")
    print("| mount | camera | its optical axis | planar depth | trained view seen | horizontal seen (+ right) "
          "| vertical seen (+ up) |")
    print("|---|---|---|---:|---:|---|---|")
    for name, (label, depth, color, d2c) in CAMERAS.items():
        mount = MOUNTS[name]
        axis = mount.optical_axis()
        up = math.degrees(math.atan2(axis[2], math.hypot(axis[0], axis[1])))
        left = math.degrees(math.atan2(axis[1], axis[0]))
        views = [(depth, mount, (np.eye(3), np.zeros(3))), (color, mount, d2c)]
        for cov in field_coverage(trained, views, args.depths):
            print(f"| {name} | {label} | {up:+.1f}° up, {left:+.1f}° left | {cov.depth_m:g} m | "
                  f"{100 * cov.fraction:.1f} % | {_span(cov.azimuth_deg)} | {_span(cov.elevation_deg)} |")


if __name__ == "__main__":
    run_script(main)
