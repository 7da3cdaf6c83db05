"""Deploy-loop step latency: a fixed-camera dodge policy with the walk policy loaded, on the CPU.

    taskset -c 0 python scripts/bench_deploy.py [--steps 3000] [--perception fixed_camera]
    taskset -c 0 python scripts/bench_deploy.py --perception state --ball-source estimator [--filter]
    taskset -c 0 python scripts/bench_deploy.py --camera realsense [--camera-worker process|thread|inline]
    taskset -c 0 python scripts/bench_deploy.py --camera realsense --camera-bag FILE.db3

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

``--camera realsense``: the robot's real camera path instead of the simulator's camera: the G1
backend in dry run beside the simulated robot, its camera a ``HeadCamera`` reading a D435i through
pyrealsense2 — a software device (``SoftwarePlayback``: the nominal D435i's 848 × 480 depth and
RGB at 60 Hz, or ``--camera-mode``) streaming, at its frame rate on the robot's clock, 40 frame
pairs pre-rendered by ray casting the simulated scene from ``--camera-mount`` as a ball flies from
3.5 m to the robot's head — or a recording (``--camera-bag``). The camera's work (syncer,
alignment, segmentation, the SDK's point cloud, the reprojection into the trained camera) runs
where ``--camera-worker`` puts it: a process of its own on another core (the default, as
``pacman-play``), a thread, or inline in the step; the node's work at the real resolution is in the
step either way. The loop then keeps the 20 ms period (``realtime``), as a camera streams in real
time, and the camera's frame rate, latency (capture to result) and mean stage times per frame
pair are printed beside the step's.
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pacman_rl.cli import ScriptParser, positive_int, run_script  # noqa: E402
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


def flight_frames(sim, mount, camera, n: int = 40):
    """``n`` (depth m, RGB) pairs of ``camera`` (a ``SoftwareD435``) on ``mount`` as the ball flies from 3.5 m
    ahead of the camera to 0.4 m (ray cast in the simulated scene: floor, ball, robot collision geoms)."""
    import mujoco

    from pacman_rl.deploy.mujoco_backend import mount_views
    from pacman_rl.robot import g1
    from pacman_rl.sim.scene import BALL_GROUP, ROBOT_COLLISION_GROUP

    m, d, ix = sim.model, sim.data, sim.index
    torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
    groups = np.zeros(6, dtype=np.uint8)
    groups[[0, BALL_GROUP, ROBOT_COLLISION_GROUP]] = 1
    rot, pos = d.xmat[torso].reshape(3, 3), d.xpos[torso]
    cam = pos + rot @ np.asarray(mount.pos)
    axis = rot @ mount.optical_axis()
    b = ix.ball_qpos.start
    saved = d.qpos[b : b + 3].copy()
    frames = []
    for dist in np.linspace(3.5, 0.4, n):
        d.qpos[b : b + 3] = cam + dist * axis + np.array([0.0, 0.25 * np.sin(dist), 0.0])
        mujoco.mj_forward(m, d)
        frames.append(mount_views(m, d, torso, mount, camera.depth_intrinsics, camera.color_intrinsics,
                                  camera.depth_to_color, groups))
    d.qpos[b : b + 3] = saved
    mujoco.mj_forward(m, d)
    return frames


def realsense_backend(meta: dict, sim, mount_name: str, bag: str | None, mode_text: str = "848x480@60",
                      worker: str = "process", cpus=None, tmp: Path | None = None):
    """The G1 in dry run beside ``sim``, its camera the RealSense path: a software D435i with the
    datasheet's fields of view at ``mode_text`` (``SoftwarePlayback``: the pre-rendered flight played
    at the camera's rate on the robot's clock), or ``bag``; the camera's work on ``worker``: a
    process of its own on ``cpus`` (``CameraProcess``), a thread, or inline in the control step."""
    from functools import partial

    from pacman_rl.deploy.camera_process import CameraProcess
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435, SoftwarePlayback
    from pacman_rl.deploy.reprojection import CameraMount, Pinhole
    from pacman_rl.deploy.unitree import G1LowLevel

    mount = CameraMount.parse(mount_name)
    clock = lambda: float(sim.data.time)  # noqa: E731 - the robot's clock in a dry run
    if bag is not None:
        opener, dev = partial(RealSenseCamera, bag=bag), "recording " + Path(bag).name
    else:
        mode = RealSenseMode.parse(mode_text)
        depth_pin = Pinhole.from_fov(mode.width, mode.height, 87.0, 58.0)
        color_pin = Pinhole.from_fov(*mode.color_size, 69.4, 42.5)
        frames = flight_frames(sim, mount, SoftwareD435(depth_pin, color_pin, fps=mode.fps))
        path = Path(tmp) / "flight.npz"
        np.savez(path, depth=np.stack([f[0] for f in frames]), rgb=np.stack([f[1] for f in frames]))
        opener = partial(SoftwarePlayback, str(path), depth_pin, color_pin, mode.fps)
        dev = f"software D435i {mode.width}x{mode.height}@{mode.fps}"
    if worker == "process":
        camera = CameraProcess(opener, meta["depth"], mount, clock=clock, cpus=cpus)
    else:
        camera = HeadCamera(opener(clock=clock), meta["depth"], mount, threaded=worker == "thread")
    return G1LowLevel(meta, dry_run=True, sim=sim, camera=camera), camera, dev


def other_cores() -> list[int] | None:
    """The cores this process is not pinned to (None: it may run on all)."""
    import os

    rest = sorted(set(range(os.cpu_count() or 1)) - os.sched_getaffinity(0))
    return rest or None


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=positive_int, default=3000)
    ap.add_argument("--perception", default="fixed_camera", choices=["fixed_camera", "state", "gimbal"])
    ap.add_argument("--ball-source", default="truth", choices=["truth", "estimator"],
                    help="a state policy's ball: the simulator's truth, or the head camera through estimator.py")
    ap.add_argument("--filter", action="store_true", help="the +filter (Joint-CBF projection) on every target")
    ap.add_argument("--camera", default="sim", choices=["sim", "realsense"],
                    help="the simulator's camera, or the real camera path (pyrealsense2) at 848 x 480")
    ap.add_argument("--camera-mount", default="d435i_trained_pose",
                    help="--camera realsense: the mount the frames are rendered from and reprojected through")
    ap.add_argument("--camera-bag", default=None, help="--camera realsense: replay this recording instead")
    ap.add_argument("--camera-mode", default="848x480@60", help="--camera realsense: the software D435i's mode")
    ap.add_argument("--camera-worker", default="process", choices=["process", "thread", "inline"],
                    help="--camera realsense: where each frame pair is read, segmented and reprojected: a process "
                         "of its own (the default, as pacman-play does), a thread, or inside the control step")
    ap.add_argument("--camera-cpus", default=None,
                    help="--camera-worker process: the cores of the camera's process, e.g. 1 (default: the cores "
                         "this process is not pinned to, e.g. all but 0 under taskset -c 0)")
    ap.add_argument("--realtime", action="store_true",
                    help="keep the 20 ms period (the default with --camera realsense; without: steps back to back)")
    ap.add_argument("--wait", default="sleep", choices=["sleep", "spin"],
                    help="in real time, how the loop waits out each period: sleep (as pacman-play), or spin (a busy "
                         "wait that keeps the core awake: deploy.loop.spin_sleep)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    from pacman_rl.contract import load_policy
    from pacman_rl.deploy.loop import DeployLoop, spin_sleep
    from pacman_rl.deploy.mujoco_backend import MujocoBackend
    from pacman_rl.envs.launcher import seeded_throws

    cell = {"fixed_camera": "link_cbf_fixedcam", "state": "link_cbf_state",
            "gimbal": "link_cbf_gimbal"}[args.perception]
    camera, camera_name, stage_ms = None, "simulator 64x36", {}
    with tempfile.TemporaryDirectory() as tmp:
        dodge = trained_shape_export(f"{cell}.yaml", Path(tmp) / "dodge")
        walk = trained_shape_export("walk.yaml", Path(tmp) / "walk")
        sim = MujocoBackend(gimbal=args.perception == "gimbal")
        backend = sim
        cpus = None
        if args.camera == "realsense":
            cpus = [int(c) for c in args.camera_cpus.split(",")] if args.camera_cpus else other_cores()
            backend, camera, camera_name = realsense_backend(load_policy(dodge)[1], sim, args.camera_mount,
                                                             args.camera_bag, args.camera_mode, args.camera_worker,
                                                             cpus, Path(tmp))
        # a camera streams in real time: with one, the loop keeps the 20 ms period (the camera's frame rate
        # and latency mean nothing on a loop faster than the robot's)
        realtime = args.realtime or camera is not None
        loop = DeployLoop(dodge, backend, walk, realtime=realtime, ball_source=args.ball_source,
                          barrier_filter=args.filter, sleep=spin_sleep if args.wait == "spin" else time.sleep)
        seconds = args.steps * loop.dt
        times = list(np.arange(1.0, seconds, 3.0))
        stats = loop.run(seconds, seeded_throws(len(times), 0), times)
        if camera is not None:
            stage_ms = {key: round(v, 3) for key, v in camera.summary().items()}
            stage_ms.update(worker=args.camera_worker, coverage_2m=round(camera.coverage((2.0,))[0].fraction, 3))
            if args.camera_worker == "process":
                stage_ms["cpus"] = cpus or "inherited"
            camera.close()
    lat = 1e3 * np.array(stats.latencies)
    row = {"policy": args.perception, "ball_source": args.ball_source, "filter": args.filter,
           "camera": camera_name + (f", mount {args.camera_mount}" if camera is not None else ""),
           "realtime": realtime, "wait": args.wait if realtime else None, "steps": len(lat),
           "mean_ms": round(float(lat.mean()), 3),
           "p99_ms": round(float(np.percentile(lat, 99)), 3), "worst_ms": round(float(lat.max()), 3),
           "deadline_misses": int((lat > 1e3 * loop.dt).sum()), "over_4ms": int((lat > 4.0).sum()),
           "worst_at_step": int(lat.argmax()), "mode_switches": stats.switches,
           "throws": stats.throws, "machine": f"{platform.processor() or platform.machine()}, torch "
                                             f"{torch.__version__}, {torch.get_num_threads()} thread"}
    if stage_ms:
        row["camera_stage_ms"] = stage_ms
    print(json.dumps(row))


if __name__ == "__main__":
    run_script(main)
