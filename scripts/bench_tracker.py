"""How well each gimbal aim keeps the ball in view (``pacman_rl.eval.gimbal.measure_aim``).

The benchmark's seeded reset throws at a frozen robot whose gimbal alone moves, aimed by the oracle
(the true ball), by the tracker (the estimate of the gimbal camera's own masked depth, with the
training's depth noise), and held at its nominal pitch (the tracker with a negligible rate limit:
the fixed camera's view). Per aim: the share of control steps from first sight to the ball's
arrival with the ball in the gimbal camera's view (any part of it, and its centre), the mean time
from launch to first sight, and the worst throw. ``--set key=value`` overrides the env config
(e.g. ``env.tracker.lead_time=0``).

    python scripts/bench_tracker.py --throws 100 --seed 0
"""

from __future__ import annotations

import time

import torch

from pacman_rl.cli import ScriptParser, positive_int, run_script
from pacman_rl.eval.gimbal import measure_aim
from pacman_rl.sim.batched import resolve_device

AIMS = {"oracle": ("oracle", []), "tracker": ("tracker", []),
        "nominal (held)": ("tracker", ["env.tracker.max_rate=1e-6"])}


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throws", type=positive_int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    resolve_device(args.device, fix="--device cpu, or --device auto")  # this script's flag
    torch.set_num_threads(1)
    print(f"{args.throws} seeded throws (seed {args.seed}), statue robot, gimbal aimed by each aim; in view = "
          "share of the control steps from first sight to arrival")
    print(f"{'aim':16s} {'in view (ball)':>15s} {'in view (centre)':>17s} {'first sight':>12s} {'worst throw':>12s}"
          f" {'gimbal range':>16s} {'time':>6s}")
    for label, (aim, sets) in AIMS.items():
        t0 = time.monotonic()
        ball = measure_aim(aim, args.throws, args.seed, args.device, [*sets, *args.set])
        centre = measure_aim(aim, args.throws, args.seed, args.device, [*sets, *args.set], whole_ball=False)
        lo, hi = ball.pitch_range_deg
        print(f"{label:16s} {100 * ball.share:14.1f}% {100 * centre.share:16.1f}% "
              f"{1e3 * ball.first_sight_s:9.0f} ms {100 * min(ball.per_throw):11.0f}% "
              f"{lo:+7.1f}..{hi:+5.1f}° {time.monotonic() - t0:5.0f}s", flush=True)


if __name__ == "__main__":
    run_script(main)
