"""Deploy-loop step latency: a fixed-camera dodge policy with the walk policy loaded, on the CPU.

    taskset -c 0 python scripts/bench_deploy.py [--steps 3000] [--perception fixed_camera]
    taskset -c 0 python scripts/bench_deploy.py --perception state --ball-source estimator [--filter]

Builds trained-shape exports (rsl-rl's 512-256-128 MLP actors with observation normalisers,
random weights: inference costs what a trained policy's does) of the dodge cell and the walk
policy, then runs ``DeployLoop`` on the CPU MuJoCo robot (its 64 × 36 head-camera depth by ray
casting, the perception node, both policies every step, the walk ↔ dodge switch and its blend)
for ``--steps`` control steps, a throw every 3 s (``--ball-source estimator``: a state policy's
ball from the same camera through ``estimator.py``, the camera's pose from the joints'
kinematics). Printed: the loop's step latency (from reading the robot to the target being ready:
what the 20 ms deadline bounds; the simulated robot's own physics runs after it, in
``send_targets``), mean, 99th percentile and worst, deadline misses, and the machine. Run it on an
otherwise idle machine; ``taskset -c 0`` pins it to one core.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pacman_rl.config import load_config  # noqa: E402
from pacman_rl.contract import actor_layout, export_policy, policy_metadata  # noqa: E402


def trained_shape_export(config: str, out: Path) -> Path:
    """An export of ``config``'s actor network (default sizes) with random weights."""
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    cfg = load_config(config)
    t, env = cfg.train, cfg.env
    layout = actor_layout(env.history, env.perception, env.camera.frame_offsets)
    dim = max(s.stop for s in layout.values())
    obs = TensorDict({"actor": torch.zeros(1, dim)}, batch_size=[1])
    actor = MLPModel(obs, {"actor": ["actor"]}, "actor", 29, list(t.actor_hidden_dims), t.activation, True,
                     distribution_cfg={"class_name": "GaussianDistribution", "init_std": 1.0})
    actor.obs_normalizer.update(torch.randn(64, dim))
    export_policy(actor, out, policy_metadata(cfg, layout, dim, 0))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--perception", default="fixed_camera", choices=["fixed_camera", "state", "gimbal"])
    ap.add_argument("--ball-source", default="truth", choices=["truth", "estimator"],
                    help="a state policy's ball: the simulator's truth, or the head camera through estimator.py")
    ap.add_argument("--filter", action="store_true", help="the +filter (Joint-CBF projection) on every target")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from pacman_rl.deploy.loop import DeployLoop
    from pacman_rl.deploy.mujoco_backend import MujocoBackend
    from pacman_rl.envs.launcher import seeded_throws

    cell = {"fixed_camera": "link_cbf_fixedcam", "state": "link_cbf_state",
            "gimbal": "link_cbf_gimbal"}[args.perception]
    with tempfile.TemporaryDirectory() as tmp:
        dodge = trained_shape_export(f"{cell}.yaml", Path(tmp) / "dodge")
        walk = trained_shape_export("walk.yaml", Path(tmp) / "walk")
        loop = DeployLoop(dodge, MujocoBackend(gimbal=args.perception == "gimbal"), walk, realtime=False,
                          ball_source=args.ball_source, barrier_filter=args.filter)
        seconds = args.steps * loop.dt
        times = list(np.arange(1.0, seconds, 3.0))
        stats = loop.run(seconds, seeded_throws(len(times), 0), times)
    lat = 1e3 * np.array(stats.latencies)
    row = {"policy": args.perception, "ball_source": args.ball_source, "filter": args.filter, "steps": len(lat),
           "mean_ms": round(float(lat.mean()), 3),
           "p99_ms": round(float(np.percentile(lat, 99)), 3), "worst_ms": round(float(lat.max()), 3),
           "deadline_misses": int((lat > 1e3 * loop.dt).sum()), "mode_switches": stats.switches,
           "throws": stats.throws, "machine": f"{platform.processor() or platform.machine()}, torch "
                                             f"{torch.__version__}, {torch.get_num_threads()} thread"}
    print(json.dumps(row))


if __name__ == "__main__":
    main()
