"""``python -m pacman_rl.motions``: import user CSV motion as a native clip, or check clips.

    python -m pacman_rl.motions import FILE.csv --format xyzw|g1deg --fps 30 --out clip.npz [--resample 50]
    python -m pacman_rl.motions check [CLIP.npz | FOLDER ...]      (default: the project's motions/)

Errors are one line on stderr and exit status 2; ``check`` exits 1 when a clip fails a check.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pacman_rl.motions", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    imp = sub.add_parser("import", help="convert a G1 motion CSV to a native .npz clip")
    imp.add_argument("csv", type=Path, help="the CSV file (no header; one frame per row)")
    imp.add_argument("--format", required=True, choices=("xyzw", "g1deg"),
                     help="xyzw: x y z qx qy qz qw + 29 joints, m/rad; "
                          "g1deg: x y z (cm) rx ry rz (deg) + 29 joints (deg)")
    imp.add_argument("--fps", type=float, default=30.0, help="frame rate of the CSV, Hz (default 30)")
    imp.add_argument("--euler", default="xyz", choices=("xyz", "XYZ"),
                     help="g1deg angles: xyz = about fixed axes x, y, z (R = Rz Ry Rx, default); XYZ = intrinsic")
    imp.add_argument("--resample", type=float, default=None, metavar="FPS",
                     help="resample to this rate before writing (the library resamples to 50 Hz on load anyway)")
    imp.add_argument("--out", type=Path, required=True, help="output .npz")
    chk = sub.add_parser("check", help="print the plausibility metrics of clips")
    chk.add_argument("paths", type=Path, nargs="*", help="clip files or folders (default: the project's motions/)")
    return parser


def _import(args) -> int:
    from pacman_rl.motions.importers import load_csv

    clip = load_csv(args.csv, args.format, fps=args.fps, euler=args.euler)
    if args.resample:
        clip = clip.resample(args.resample)
    clip.name = args.out.stem
    out = clip.save(args.out)
    print(f"wrote {out}: {clip.num_frames} frames, {clip.duration:.2f} s at {clip.fps:g} fps")
    return 0


def _check(args) -> int:
    from pacman_rl.motions.clip import MotionClip
    from pacman_rl.motions.features import MOTION_DIR
    from pacman_rl.motions.plausibility import Plausibility, check_clip

    files = []
    for path in args.paths or [MOTION_DIR]:
        if path.is_dir():
            files += sorted(path.glob("*.npz"))
        else:
            files.append(path)
    if not files:
        raise FileNotFoundError(f"no clips (*.npz) in {', '.join(map(str, args.paths or [MOTION_DIR]))}")
    print(Plausibility.HEADER)
    failed = []
    for f in files:
        report = check_clip(MotionClip.load(f))
        print(report.row())
        failed += report.failures()
    for line in failed:
        print(f"FAIL {line}", file=sys.stderr)
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _import(args) if args.command == "import" else _check(args)
    except (ValueError, OSError, KeyError) as err:  # ClipError is a ValueError: already one line
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
