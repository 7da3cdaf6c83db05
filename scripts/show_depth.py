"""Look at what the policy sees: the stacked depth observation of a few worlds over one throw.

    python scripts/show_depth.py --out depth_strip.png [--worlds 4] [--steps 40] [--rrd depth.rrd]

Runs a camera-mode DodgeEnv (frozen default pose, one seeded frontal throw per world, evaluation
frames without randomisation unless ``--randomize``) on the CPU and writes a PNG: one block of rows
per world, one column per control step, each cell the four stacked frames (newest on top) scaled
up, dark = near, white = empty. ``--rrd`` also writes a rerun recording of the same frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pacman_rl.cli import ScriptParser, positive_int, run_script  # noqa: E402
from pacman_rl.config import load_config  # noqa: E402
from pacman_rl.envs.dodge import DodgeEnv  # noqa: E402
from pacman_rl.envs.launcher import seeded_throws  # noqa: E402
from pacman_rl.envs.perception import FRAME_H, FRAME_W  # noqa: E402

SCALE = 8


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("depth_strip.png"))
    ap.add_argument("--worlds", type=positive_int, default=4)
    ap.add_argument("--steps", type=positive_int, default=40)
    ap.add_argument("--perception", default="fixed_camera", choices=["fixed_camera", "gimbal"])
    ap.add_argument("--randomize", action="store_true", help="show the training-time corruptions")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rrd", type=Path, default=None, help="also write a rerun recording here")
    args = ap.parse_args(argv)

    n = args.worlds
    cfg = load_config("base.yaml", ["device=cpu", f"env.num_envs={n}", f"env.perception={args.perception}",
                                    f"env.camera.randomize={'true' if args.randomize else 'false'}"])
    env = DodgeEnv(cfg, freeze_robot=True)
    throws = seeded_throws(n, args.seed, cfg.env.throws)
    env.set_throw_schedule(throws.index(torch.arange(n).unsqueeze(1)), torch.full((n, 1), 0.1))
    env.reset_all()
    slot = env.layout["depth"]
    rec = None
    if args.rrd is not None:
        import rerun as rr

        rr.init("pacman_depth")
        rr.save(str(args.rrd))
        rec = rr
    columns = []
    for step in range(args.steps):
        obs, *_ = env.step(torch.zeros(n, env.num_actions))
        stack = obs["actor"][:, slot.start : slot.stop].reshape(n, slot.frames, FRAME_H, FRAME_W).cpu().numpy()
        columns.append(stack)
        if rec is not None:
            rec.set_time("step", sequence=step)
            for w in range(n):
                rec.log(f"world{w}/depth", rec.DepthImage(stack[w, 0], meter=1.0))
    video = np.stack(columns, axis=1)  # (n, steps, frames, 9, 16)
    rows = []
    for w in range(n):
        cells = [np.concatenate(list(video[w, s]), axis=0) for s in range(args.steps)]  # frames stacked vertically
        cells = [np.pad(c, 1, constant_values=0.5) for c in cells]
        rows.append(np.concatenate(cells, axis=1))
    img = np.concatenate([np.pad(r, ((2, 2), (0, 0)), constant_values=0.25) for r in rows], axis=0)
    img = cv2.resize((255 * img).astype(np.uint8), None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_NEAREST)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), img)
    print(f"wrote {args.out} ({n} worlds × {args.steps} steps; each cell: frames 0, 3, 8, 18 steps ago, top to bottom)")


if __name__ == "__main__":
    run_script(main)
