"""Console entry points: ``pacman-train``, ``pacman-eval``, ``pacman-play``.

Each parses its flags, turns expected failures (bad config, missing file, shape mismatch) into
one line on stderr with exit code 2, and hands the work to the module that owns it.
"""

from __future__ import annotations

import argparse
import sys

from pacman_rl.config import ConfigError


def _fail(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


class _Parser(argparse.ArgumentParser):
    """argparse with a bad flag reported as one line (not the usage block), exit code 2."""

    def error(self, message: str) -> None:
        _fail(f"{message} ({self.prog} --help lists the flags)")


def _run(fn, args, precheck=None, interrupted: str = "interrupted (Ctrl-C)") -> None:
    """``precheck(args)`` first (checks that need no torch: a bad config fails in a second), then
    ``fn(args)``; expected failures are one line with exit code 2, a Ctrl-C outside training one
    line (``interrupted``) with exit code 130."""
    try:
        if precheck is not None:
            precheck(args)
        from pacman_rl.deploy.realsense import CameraError
        from pacman_rl.sim.scene import AssetError

        _quiet(getattr(args, "verbose", False))
        _set_threads()
        try:
            fn(args)
        except (AssetError, CameraError, NotImplementedError) as err:
            _fail(_first_line(err))
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError) as err:
        _fail(_first_line(err))
    except KeyboardInterrupt:
        sys.stdout.flush()
        print(interrupted, file=sys.stderr, flush=True)
        raise SystemExit(130) from None


def run_script(main) -> None:
    """``python scripts/<name>.py``: ``main()`` failing as the console scripts do: an expected
    failure (a bad config, override or flag value, a missing file, no CUDA device) one line on
    stderr with exit code 2, a Ctrl-C one line with exit code 130, never a traceback of them."""
    try:
        from pacman_rl.deploy.realsense import CameraError

        main()
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError, CameraError, NotImplementedError) as err:
        _fail(_first_line(err))
    except KeyboardInterrupt:
        sys.stdout.flush()
        print("interrupted (Ctrl-C)", file=sys.stderr, flush=True)
        raise SystemExit(130) from None


def _first_line(err: BaseException) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Where a user sets torch's CPU threads himself; then ``_set_threads`` leaves them alone."""


def busy_cores(seconds: float = 0.25) -> float:
    """Cores kept busy by other processes right now: the machine's CPU use over ``seconds``
    (``/proc/stat``), else the 1-minute load average."""
    import os
    import time

    def sample():
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
        return sum(values), values[3] + values[4]  # total, idle + iowait

    try:
        t0, i0 = sample()
        time.sleep(seconds)
        t1, i1 = sample()
        return (os.cpu_count() or 1) * (1.0 - (i1 - i0) / max(t1 - t0, 1))
    except (OSError, ValueError, IndexError):
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0


def free_cores(cores: int, busy: float) -> int:
    """Torch threads for ``cores`` usable cores of which ``busy`` are taken by others (≥ 1)."""
    return max(1, min(cores, round(cores - busy)))


def _set_threads() -> None:
    """Torch's CPU threads to suit the machine: the cores this process may use, less those other
    processes keep busy (torch's default of one thread per core makes a busy 2-core machine 3-5×
    slower: README "Measured speed"), unless ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` say."""
    import os

    import torch

    if any(v in os.environ for v in THREAD_VARIABLES):
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    torch.set_num_threads(free_cores(cores, busy_cores()))


def _quiet(verbose: bool) -> None:
    """Quiet by default: no GitPython refresh warning, no Warp start-up banner or CUDA-driver
    warning on a machine without CUDA (``--verbose`` shows them)."""
    import os

    import pacman_rl

    os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
    pacman_rl.VERBOSE = verbose


def _int_at_least(minimum: int):
    """An argparse type: a whole number ≥ ``minimum``, else one line saying so."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be ≥ {minimum}, got {value}")
        return value
    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


ScriptParser, positive_float = _Parser, _positive_float
positive_int, non_negative_int = _positive_int, _non_negative_int
"""The one-line argparse and its number types, for ``scripts/`` (with ``run_script``)."""


def train_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="pacman-train", description="Train a dodge (or walk) policy with PPO or SAC (each with the "
                 "AMP motion prior), or distil a state teacher into a camera student by DAgger; or continue a run.")
    ap.add_argument("--config", default=None, help="YAML path, or a bare name in the project's configs/ (a new run; "
                    "with --resume it replaces the run's own config, and the changes are named)")
    ap.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                    help="override config fields (repeatable; later items win)")
    ap.add_argument("--run-dir", default=None, help="where checkpoints, logs and exports go (default: a new folder "
                    "under runs/, or the resumed checkpoint's run directory)")
    ap.add_argument("--resume", default=None, help="continue from a checkpoint (RUN/latest.pt, model_<n>.pt or "
                    "resume.pt, or a run directory) with the run's own config (RUN/config.yaml)")
    ap.add_argument("--force", action="store_true", help="overwrite an existing run directory")
    ap.add_argument("--verbose", action="store_true", help="show library start-up messages and model summaries")
    return ap


def train_main(argv=None) -> None:
    def run(args) -> None:
        from pacman_rl.rl.train import train

        out = train(args.config, args.set, run_dir=args.run_dir, resume=args.resume, force=args.force,
                    verbose=args.verbose)
        print(f"run directory: {out}", flush=True)

    def precheck(args) -> None:
        from pacman_rl.rl.run_record import check_quickly

        check_quickly(args.config, args.set, args.resume)

    try:
        _run(run, train_parser().parse_args(argv), precheck,
             "interrupted (Ctrl-C) before training began: nothing was written")
    except SystemExit as end:  # a stopped run (130 for a Ctrl-C, saved) or a failure
        _exit_if_cuda(end.code)
        raise
    _exit_if_cuda(0)


def _exit_if_cuda(code) -> None:
    """End a CUDA process without interpreter teardown, with exit code ``code``. On an H200,
    finished training processes (checkpoint, export and tensorboard log already closed) often
    hung in teardown until killed; everything worth keeping is on disk, so skip the finalizers."""
    import os

    if "torch" not in sys.modules:  # failed before torch: nothing to tear down
        return
    import torch

    if torch.cuda.is_available() and torch.cuda.is_initialized():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0 if code is None else code if isinstance(code, int) else 1)


def eval_main(argv=None) -> None:
    ap = _Parser(prog="pacman-eval", description="Controlled dodge benchmark (seeded throws).")
    ap.add_argument("--policy", default=None, help="statue (the default: the statue floor) | zero | PATH/policy.pt")
    ap.add_argument("--grid", default=None, help="runs directory: evaluate every cell of the grid")
    ap.add_argument("--regime", default=None, choices=["reset", "deployment", "walking", "both"],
                    help="default: both with --grid, else reset (both: reset and deployment, only with --grid; "
                         "walking: throws at a robot walking on seeded commands)")
    ap.add_argument("--throws", type=_non_negative_int, default=100,
                    help="seeded throws (0: the walking regime of a walk policy alone, for its tracking and falls)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--num-envs", type=_positive_int, default=None, help="worlds at once (default: one per throw)")
    ap.add_argument("--out", default=None, help="write throws.json and result.json here")
    ap.add_argument("--perception", default=None, choices=["state", "fixed_camera", "gimbal"],
                    help="observation to feed (default: the policy.json's, or state)")
    ap.add_argument("--walk-policy", default=None,
                    help="deployment regime: export of configs/walk.yaml (--grid: default, the latest one under GRID)")
    ap.add_argument("--rounds", type=_positive_int, default=None,
                    help="throws per world: deployment regime (default 12), walking regime (default 4)")
    ap.add_argument("--seconds", type=_positive_float, default=20.0,
                    help="walking regime: how long each world walks, s")
    ap.add_argument("--handover", default="throw", choices=["throw", "station"],
                    help="deployment regime: when the dodge policy takes over (throw: at the throw, from the walk "
                         "policy holding the robot at its station, no blend, the paper's protocol; station: once "
                         "back at the station, standing until the throw)")
    ap.add_argument("--record", default=None, metavar="OUT.rrd", help="rerun recording of the first throws")
    ap.add_argument("--record-throws", type=_positive_int, default=4, help="how many throws --record keeps")
    ap.add_argument("--jobs", type=_positive_int, default=1,
                    help="--grid: entries evaluated at once (worker processes)")
    ap.add_argument("--barrier-filter", action="store_true",
                    help="execute the Joint-CBF projection of the policy's targets (+filter)")
    ap.add_argument("--ball-source", default=None, choices=["truth", "estimator"],
                    help="what a state policy's ball terms and the +filter read: the simulator's truth, or the "
                         "estimate from the head camera's noisy masked depth (estimator.py); default: what the "
                         "policy was trained on (policy.json), else truth; --grid: the truth-trained cells' "
                         "(default truth)")
    ap.add_argument("--gimbal-aim", default=None, choices=["oracle", "tracker"],
                    help="a gimbal policy's aim: the true ball (oracle) or the estimate from the gimbal camera's own "
                         "depth (tracker); default: the one it was trained with (policy.json)")
    ap.add_argument("--camera-perturb", nargs="+", default=None, metavar="AXIS=V1,V2,...",
                    help="a camera policy under fixed camera perturbations, one axis at a time, on the reset "
                         "regime's throws: pitch / yaw / roll (degrees), fovy (%%), x / y / z (cm on the mount), "
                         "occluders (collision or visual: the robot's capsules or meshes hide the ball), e.g. "
                         "pitch=-3,0,3 fovy=-5,0,5; writes camera_sweep.md / .csv / .png to --out")
    ap.add_argument("--camera-noise", default="off", choices=["off", "train", "both"],
                    help="a camera policy's depth: clean (off, the paper's benchmark) or with the training's "
                         "randomisation (train: dropout, depth noise, edge flicker, wobbling clutter; seeded); "
                         "--grid: both evaluates every camera cell clean and noisy, side by side")
    ap.add_argument("--verbose", action="store_true", help="show library start-up messages")

    def run(args) -> None:
        from pacman_rl.eval.benchmark import evaluate
        from pacman_rl.eval.grid import run_grid
        from pacman_rl.sim.batched import resolve_device

        resolve_device(args.device, fix="--device cpu, or --device auto")
        if args.grid is not None and args.gimbal_aim is not None:
            raise ValueError("--gimbal-aim is for one --policy: the grid runs each gimbal cell with the aim it was "
                             "trained with (its own row)")

        if args.throws == 0 and args.regime != "walking":
            raise ValueError("--throws 0 is for the walking regime of a walk policy alone (--regime walking "
                             "--walk-policy DIR); the other regimes need at least one throw")
        if args.camera_perturb is not None:
            from pacman_rl.eval.camera import parse_perturbations, run_camera_sweep

            if args.policy is None:
                raise ValueError("--camera-perturb needs --policy (a camera policy's export)")
            axes = parse_perturbations(args.camera_perturb)
            out = args.out or "camera_sweep"
            run_camera_sweep(args.policy, axes, args.throws, args.seed, args.device, out, args.camera_noise,
                             args.num_envs)
            print(f"wrote {out}/camera_sweep.md, camera_sweep.csv, camera_sweep.png")
            return
        if args.grid is not None:
            regimes = ("reset", "deployment") if args.regime in (None, "both") else (args.regime,)
            run_grid(args.grid, args.out or "eval_grid", args.throws, args.seed, args.device, args.num_envs,
                     camera_noise=args.camera_noise,
                     regimes=regimes, rounds=args.rounds or 12, jobs=args.jobs, ball_source=args.ball_source or "truth",
                     handover=args.handover, walk_policy=args.walk_policy)
            print(f"wrote {args.out or 'eval_grid'}/results.csv, results.md, success_vs_observability.png")
            return

        if args.regime == "both":
            raise ValueError("--regime both needs --grid; evaluate one policy with --regime reset or deployment")
        if args.camera_noise == "both":
            raise ValueError("--camera-noise both is for --grid; evaluate one policy with off or train")
        policy = args.policy
        if policy is None and not (args.regime == "walking" and args.walk_policy):
            print("no --policy: evaluating the statue floor (the frozen default pose); pass --policy "
                  "PATH/policy.pt to evaluate a trained policy", flush=True)
            policy = "statue"
        result = evaluate(policy, args.throws, args.seed, args.regime or "reset", args.device,
                          args.num_envs, args.out, args.perception, args.barrier_filter, args.walk_policy,
                          args.rounds, args.record, args.record_throws, args.ball_source, args.handover,
                          args.gimbal_aim, args.seconds, args.camera_noise)
        print(result.summary())

    _run(run, ap.parse_args(argv), interrupted="interrupted (Ctrl-C): no result written")


def play_main(argv=None) -> None:
    ap = _Parser(prog="pacman-play", description="50 Hz deploy loop on a CPU MuJoCo robot or a G1.")
    ap.add_argument("--policy", required=True, help="export directory (policy.pt + policy.json)")
    ap.add_argument("--walk-policy", default=None)
    ap.add_argument("--backend", default="mujoco", choices=["mujoco", "unitree"])
    ap.add_argument("--seconds", type=_positive_float, default=10.0, help="how long to run the loop, s")
    ap.add_argument("--throws", type=_non_negative_int, default=3,
                    help="simulated robot: seeded throws, one every --every s")
    ap.add_argument("--every", type=_positive_float, default=3.0, help="seconds between throws")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-realtime", action="store_true", help="run as fast as possible (timing still measured)")
    ap.add_argument("--dry-run", action="store_true",
                    help="unitree backend: pack and validate every command, send nothing; a simulated G1 "
                         "(CPU MuJoCo) stands in for the robot and its head camera")
    ap.add_argument("--ball-source", default="truth", choices=["truth", "estimator"],
                    help="a state policy's ball and the +filter's: the backend's ball state (simulator truth, an "
                         "external tracker) or the estimate from the backend's depth camera and ball mask "
                         "(estimator.py)")
    ap.add_argument("--filter", "--barrier-filter", dest="barrier_filter", action="store_true",
                    help="+filter: send the Joint-CBF projection of each target (needs a ball: --ball-source)")
    ap.add_argument("--gimbal-aim", default=None, choices=["oracle", "tracker"],
                    help="mujoco backend, gimbal policy: what points the gimbal, the true ball (oracle) or the robot's "
                         "estimate from its own camera (tracker); default: the one it was trained with (policy.json)")
    ap.add_argument("--command", default=None, metavar="goto|VX,VY,WZ",
                    help="one policy that walks and dodges (no --walk-policy): its velocity command, the go-to "
                         "controller's back to where the robot started (goto: the default for a walking-dodge "
                         "policy) or a constant body-frame twist, m/s and rad/s (a joystick held still)")
    ap.add_argument("--handover", default="throw", choices=["throw", "station"],
                    help="with --walk-policy: the walk policy keeps the robot until a throw is detected, then the "
                         "dodge policy takes over at once (throw, the paper's), or the dodge policy takes over once "
                         "back at the station (station)")
    ap.add_argument("--record", default=None, metavar="OUT.rrd",
                    help="rerun log of targets, depth, mode, gates (and the true and estimated ball)")
    ap.add_argument("--camera", default="sim", choices=["sim", "realsense"],
                    help="unitree backend: the head camera: the simulated G1's (dry run; none on the real G1) or a "
                         "RealSense D435/D435i (deploy/realsense.py: aligned depth + RGB, --ball-color segmentation, "
                         "reprojected into the trained camera)")
    ap.add_argument("--camera-bag", default=None, metavar="FILE",
                    help="--camera realsense: replay this recording (.db3, or an older .bag) instead of the camera, "
                         "paced by the robot's clock")
    ap.add_argument("--camera-record", default=None, metavar="FILE.db3",
                    help="--camera realsense: record the camera's depth and RGB to this file")
    ap.add_argument("--camera-mount", default="g1_head_d435i", metavar="NAME|x,y,z,roll,pitch,yaw",
                    help="--camera realsense: the camera's pose on the torso link: g1_head_d435i (the default: the "
                         "G1's head camera, Unitree's URDF), d435i_trained_pose, zed_mini_like, or x,y,z (m), roll, "
                         "pitch, yaw (degrees, URDF convention)")
    ap.add_argument("--camera-mode", default="848x480@60", metavar="WxH@FPS[,CWxCH]",
                    help="--camera realsense: depth (and RGB) size and rate (default 848x480@60)")
    ap.add_argument("--camera-serial", default=None, help="--camera realsense: which camera (default: the only one)")
    ap.add_argument("--camera-cpus", default=None, metavar="N[,N]",
                    help="--camera realsense: the cores of the camera's process (read, align, segment, reproject), "
                         "e.g. 3 (default: any the OS gives it); keep them apart from the control loop's")
    ap.add_argument("--ball-color", default="orange", metavar="NAME[,NAME]",
                    help="--camera realsense: the ball's colour presets for the RGB segmenter (deploy/segmenter.py)")
    ap.add_argument("--verbose", action="store_true", help="show library start-up messages")

    def run(args) -> None:
        from pacman_rl.contract import check_export_role, load_policy, trained_with
        from pacman_rl.deploy.loop import DeployLoop
        from pacman_rl.envs.launcher import seeded_throws

        meta = load_policy(args.policy)[1]
        check_export_role(meta, args.policy, "--policy")
        if args.walk_policy is not None:  # before a backend or a camera starts
            check_export_role(load_policy(args.walk_policy)[1], args.walk_policy, "--walk-policy")
        _check_camera_flags(args)
        gimbal = meta.get("perception") == "gimbal"
        if args.gimbal_aim is not None and not gimbal:
            raise ValueError(f"--gimbal-aim points a gimbal: this {meta.get('perception')} policy has none")
        sim = None
        if args.backend == "mujoco" or args.dry_run:
            from pacman_rl.deploy.mujoco_backend import MujocoBackend

            aim = (args.gimbal_aim or trained_with(meta, "gimbal_aim", "oracle")) if gimbal else "oracle"
            sim = MujocoBackend(gimbal=gimbal, gimbal_aim=aim)
        if args.backend == "mujoco":
            backend = sim
        else:
            from pacman_rl.deploy.unitree import SDK_SOURCE, G1LowLevel, SDKMissingError

            camera = sim.camera if sim is not None else None
            if args.camera == "realsense":
                camera = _realsense_camera(args, meta, sim)
            try:
                backend = G1LowLevel(meta, dry_run=args.dry_run, sim=sim, camera=camera)
            except SDKMissingError as err:
                _close_camera(camera)
                raise ValueError(f"--backend unitree needs unitree_sdk2py to drive the robot ({err.missing} not "
                                 f"importable): install it from {SDK_SOURCE}, or pass --dry-run to check every "
                                 "command against a simulated G1 without it") from None
            except BaseException:
                _close_camera(camera)
                raise
        recorder = None
        try:
            if args.record:
                from pacman_rl.viz.record import LoopRecorder

                recorder = LoopRecorder(args.record)
            loop = DeployLoop(args.policy, backend, args.walk_policy, realtime=not args.no_realtime,
                              recorder=recorder, ball_source=args.ball_source, barrier_filter=args.barrier_filter,
                              handover=args.handover, commands=_command_source(args, meta))
        except BaseException:  # the loop never ran: stop a real camera (its recording), command nothing
            _close_camera(getattr(backend, "_camera", None))
            raise
        times = [1.0 + args.every * k for k in range(args.throws)] if sim is not None else []
        stats = loop.run(args.seconds, seeded_throws(max(args.throws, 1), args.seed), times)
        print(stats.summary(), flush=True)
        if stats.interrupted:  # ramped down and summed up, marked interrupted: still a Ctrl-C's exit code
            raise SystemExit(130)

    _run(run, ap.parse_args(argv))


def _command_source(args, meta: dict):
    """``--command``: the one walking-dodge policy's velocity command source (None: zero, the
    paper's standing dodge policy); a walking-dodge export (trained with ``env.walking``) without a
    walk policy walks on the go-to controller unless told otherwise."""
    from pacman_rl.deploy.loop import constant_command, goto_commands

    walking = float((((meta.get("config") or {}).get("env") or {}).get("walking") or {}).get("fraction", 0.0)) > 0
    text = args.command if args.command is not None else ("goto" if walking and args.walk_policy is None else None)
    if text is None:
        return None
    if args.walk_policy is not None:
        raise ValueError("--command is for one policy that walks and dodges: give it no --walk-policy")
    if text == "goto":
        return goto_commands
    try:
        vx, vy, wz = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--command {text!r}: expected goto or VX,VY,WZ (m/s, m/s, rad/s)") from None
    return constant_command(vx, vy, wz)


def _check_camera_flags(args) -> None:
    """One line for a camera flag that cannot apply."""
    if args.camera == "realsense" and args.backend != "unitree":
        raise ValueError("--camera realsense is the G1's head camera: use it with --backend unitree (add --dry-run "
                         "to run it beside a simulated G1, e.g. replaying a recording with --camera-bag)")
    if args.camera != "realsense":
        given = [flag for flag, value in (("--camera-bag", args.camera_bag), ("--camera-record", args.camera_record),
                                          ("--camera-serial", args.camera_serial)) if value is not None]
        if given:
            raise ValueError(f"{given[0]} needs --camera realsense")
    if args.camera_bag is not None and (args.camera_record is not None or args.camera_serial is not None):
        raise ValueError("--camera-bag replays a recording: it takes no --camera-record or --camera-serial")


def _close_camera(camera) -> None:
    close = getattr(camera, "close", None)
    if callable(close):
        close()


def _realsense_camera(args, meta: dict, sim):
    """The head camera of ``--camera realsense``, in a process of its own (``CameraProcess``): its
    stamps on the robot's clock (the simulated G1's time in a dry run beside one, else
    ``time.monotonic``, as ``G1LowLevel.read_state``)."""
    import time
    from functools import partial

    from pacman_rl.deploy.camera_process import CameraProcess
    from pacman_rl.deploy.realsense import RealSenseCamera, RealSenseMode, import_realsense
    from pacman_rl.deploy.reprojection import CameraMount
    from pacman_rl.deploy.segmenter import ColorSegmenter

    mount = CameraMount.parse(args.camera_mount)
    mode = RealSenseMode.parse(args.camera_mode)
    segmenter = ColorSegmenter(tuple(c.strip() for c in args.ball_color.split(",") if c.strip()))
    cpus = [int(c) for c in args.camera_cpus.split(",")] if args.camera_cpus else None
    import_realsense()  # pyrealsense2 missing: one line here, before a process starts
    clock = (lambda: float(sim.data.time)) if sim is not None else time.monotonic
    opener = partial(RealSenseCamera, mode, bag=args.camera_bag, record=args.camera_record, serial=args.camera_serial)
    camera = CameraProcess(opener, meta["depth"], mount, segmenter, clock=clock, cpus=cpus)  # off the control core
    print(camera.coverage_line(), flush=True)
    return camera

