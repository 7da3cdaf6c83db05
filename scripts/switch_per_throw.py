"""When the deploy loop's switch hands over, throw by throw: the truth's ball against the estimator's.

    python scripts/switch_per_throw.py [--policy policies/link_cbf_state/export] [--walk-policy results/walk_cpu/export]
                                       [--throws 12] [--every 3] [--seed 0]

Runs ``DeployLoop`` on the CPU MuJoCo robot as ``pacman-play --no-realtime`` does (throw k at
1 + k·every s), once per ball source, and prints per throw: its threat (U/D), the control steps from
its launch to the dodge policy taking over (``-``: not within 0.6 s), and ``(down)`` where the robot
had fallen by then; then the mode switches and falls.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main(argv=None) -> None:
    from pacman_rl.cli import ScriptParser, positive_float, positive_int, run_script

    ap = ScriptParser(prog="switch_per_throw.py", description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="policies/link_cbf_state/export")
    ap.add_argument("--walk-policy", default="results/walk_cpu/export")
    ap.add_argument("--throws", type=positive_int, default=12)
    ap.add_argument("--every", type=positive_float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    run_script(lambda: _run(args))


def _run(args) -> None:
    from pacman_rl.deploy.loop import DeployLoop
    from pacman_rl.deploy.mujoco_backend import MujocoBackend
    from pacman_rl.envs.launcher import seeded_throws

    class Backend(MujocoBackend):
        """The CPU robot that also keeps the pelvis height after each control step."""

        def send_targets(self, q_target):
            super().send_targets(q_target)
            self.heights.append(float(self.data.qpos[2]))

    throws = seeded_throws(args.throws, args.seed)
    times = [1.0 + args.every * k for k in range(args.throws)]
    for source in ("truth", "estimator"):
        backend = Backend()
        backend.heights = []
        loop = DeployLoop(args.policy, backend, args.walk_policy, realtime=False, ball_source=source)
        stats = loop.run(times[-1] + args.every, throws, times)
        modes, heights = stats.modes, backend.heights
        cells = []
        for k, at in enumerate(stats.throw_steps):
            window = modes[at : at + 31]
            took = window.index("dodge") if "dodge" in window else "-"
            down = "(down)" if min(heights[at : at + 5]) < 0.5 else ""
            cells.append(f"{k}{'U' if bool(throws.up[k]) else 'D'}:{took}{down}")
        print(f"{source}: switches {stats.switches}, falls {stats.falls}; " + " ".join(cells), flush=True)


if __name__ == "__main__":
    main()
