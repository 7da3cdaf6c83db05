"""Simulator throughput: raw MuJoCo-Warp physics vs DodgeEnv control steps, in one run.

Cells: every ``--perception`` mode with no barrier, then every ``--barrier`` mode with the state
oracle, so each row differs from the ``state``/``none`` row in one thing.

    python scripts/bench_sim.py --device cpu --worlds 4 64
    python scripts/bench_sim.py --device cuda --worlds 1024 4096 8192 --perception state fixed_camera gimbal \
        --barrier link_cbf joint_cbf joint_cbf_filter

Baseline: ``mujoco_warp.step`` of the very same scene and world count, ``substeps`` steps per
launch (one captured warp graph: a CUDA graph on the GPU, a recorded launch stream on the CPU;
``--eager-warp``: Python launches for both), no Python work between launches. Then ``DodgeEnv.step`` with
random actions (throws, rewards, resets and observations included) for each perception mode.
Printed: physics steps/s of both (a control step is ``substeps`` physics steps), control steps/s
of the env, the ratio env / raw, and for camera modes the time of one render of every world
(refit + ray trace + mask + pooling) and its share of the env step. Results also go to ``--out``
as JSON when given.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import mujoco_warp as mjw  # noqa: E402

from pacman_rl.cli import ScriptParser, positive_float, positive_int, run_script  # noqa: E402
from pacman_rl.config import load_config  # noqa: E402
from pacman_rl.envs.dodge import DodgeEnv  # noqa: E402
from pacman_rl.sim.batched import resolve_device  # noqa: E402


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()
        wp.synchronize()


def device_name(device: str) -> str:
    if device == "cuda":
        return torch.cuda.get_device_name(0)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def bench_raw(env: DodgeEnv, seconds: float) -> float:
    """Physics steps/s of bare ``mjw.step`` on the env's own Model/Data (all worlds)."""
    sim = env.sim
    m, d = sim.model, sim.data

    def physics():
        for _ in range(sim.substeps):
            mjw.step(m, d)

    with wp.ScopedDevice(sim.wp_device):
        physics()
        launch = physics
        if sim.graphs:  # as the env runs it: a CUDA graph, or a recorded CPU launch stream
            with wp.ScopedCapture() as cap:
                physics()
            launch = lambda: wp.capture_launch(cap.graph)  # noqa: E731
        launch()
        _sync(sim.device)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            launch()
            n += 1
            if sim.device == "cuda" and n % 20 == 0:
                _sync(sim.device)
        _sync(sim.device)
        dt = time.perf_counter() - t0
    return n * sim.substeps * sim.num_worlds / dt


def bench_env(env: DodgeEnv, seconds: float) -> float:
    """Control steps/s (all worlds) of ``DodgeEnv.step`` with random actions."""
    actions = 0.3 * torch.randn(env.num_envs, env.num_actions, device=env.device)
    for _ in range(3):
        env.step(actions)
    _sync(env.sim.device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        env.step(actions)
        n += 1
        if env.sim.device == "cuda" and n % 20 == 0:
            _sync(env.sim.device)
    _sync(env.sim.device)
    return n * env.num_envs / (time.perf_counter() - t0)


def bench_render(env: DodgeEnv, seconds: float) -> float:
    """Seconds per ``DepthCamera.render()`` of all worlds (0 for the state oracle)."""
    if not env.perception.uses_camera:
        return 0.0
    cam = env.perception.camera
    cam.render()
    _sync(env.sim.device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        cam.render()
        n += 1
    _sync(env.sim.device)
    return (time.perf_counter() - t0) / n


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--worlds", type=positive_int, nargs="+", default=[4, 64])
    ap.add_argument("--perception", nargs="+", default=["state"], choices=["state", "fixed_camera", "gimbal"])
    ap.add_argument("--barrier", nargs="+", default=["none"],
                    choices=["none", "link_cbf", "joint_cbf", "joint_cbf_filter"])
    ap.add_argument("--seconds", type=positive_float, default=5.0, help="timing window per measurement")
    ap.add_argument("--config", default="base.yaml")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-cuda-graph", action="store_true", help="run DodgeEnv.step eagerly (warp graphs only)")
    ap.add_argument("--eager-warp", action="store_true",
                    help="launch every warp kernel from Python (no captured warp graphs), baseline and env alike")
    ap.add_argument("--out", type=Path, default=None, help="write results as JSON here")
    args = ap.parse_args(argv)
    resolve_device(args.device, fix="--device cpu, or --device auto")  # this script's flag, before any world

    rows = []
    cells = [(p, "none") for p in args.perception] + [("state", b) for b in args.barrier if b != "none"]
    for n in args.worlds:
        for mode, barrier in cells:
            cfg = load_config(args.config, [f"device={args.device}", f"env.num_envs={n}",
                                            f"env.perception={mode}", f"env.barrier={barrier}", *args.set])
            env = DodgeEnv(cfg, cuda_graph=False if args.no_cuda_graph else None)
            env.sim.graphs = not args.eager_warp
            raw = bench_raw(env, args.seconds)
            ctrl = bench_env(env, args.seconds)
            render_s = bench_render(env, args.seconds / 2)
            step_s = n / ctrl
            rows.append(dict(worlds=n, perception=mode, barrier=barrier, raw_physics_steps_s=raw,
                             env_control_steps_s=ctrl,
                             env_physics_steps_s=ctrl * env.sim.substeps, ratio=ctrl * env.sim.substeps / raw,
                             step_ms=1e3 * step_s, render_ms=1e3 * render_s, render_share=render_s / step_s))
            name = device_name(env.sim.device)
            print(f"[{n} worlds, {mode}, {barrier}] raw {raw:,.0f} physics steps/s, env {ctrl:,.0f} control steps/s, "
                  f"render {1e3 * render_s:.2f} ms of {1e3 * step_s:.2f} ms", flush=True)
            del env
            if args.device != "cpu" and torch.cuda.is_available():
                torch.cuda.empty_cache()

    print(f"\nDevice: {name}; {cfg.sim.substeps} physics substeps per control step; mujoco_warp {mjw.__version__}")
    print("| worlds | perception | barrier | raw mjwarp physics steps/s | DodgeEnv control steps/s "
          "| env physics-equiv / raw | step ms | render ms | render share |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['worlds']} | {r['perception']} | {r['barrier']} | {r['raw_physics_steps_s']:,.0f} "
              f"| {r['env_control_steps_s']:,.0f} "
              f"| {r['ratio']:.2f} | {r['step_ms']:.2f} | {r['render_ms']:.2f} | {100 * r['render_share']:.0f} % |")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"device": name, "rows": rows}, indent=2))


if __name__ == "__main__":
    run_script(main)
