"""``pacman-train``: config → environment → learner → runner, for a new run or one that goes on.

Owns what one invocation decides before the runner takes over: the config (the ``--config`` file
and its ``--set`` items, or, resuming without ``--config``, the run's own record ``config.yaml``,
``rl/run_record.py``, else the config saved in the checkpoint), one line naming what an explicit
config changes against the run, the settings it takes on a CPU where the user chose none (64
worlds, ``learners.CPU_SIZES``) and says so, the early one-line checks (teacher, a checkpoint of
another cell or learner, nothing left to train), the run directory (refused when it holds
another run; removed again when a run is abandoned before its first checkpoint), the header
lines, the stop requests (SIGINT / SIGTERM: the run saves, prints the command that resumes it
and ends with exit code 128 + the signal's number, 130 for a Ctrl-C), and the
multi-process set-up under ``torchrun`` (one process per GPU over NCCL, or gloo on the CPU; each
process owns its own worlds and seed, rank 0 alone writes and prints). The loop is
``rl/runner.py``'s, the learners' configurations ``rl/learners.py``'s, the checkpoint files
``rl/checkpoint.py``'s, the console ``rl/console.py``'s; their public names are importable from
here as before.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import signal
import time
from pathlib import Path

import torch

from pacman_rl import PROJECT_ROOT
from pacman_rl.config import (
    Config,
    ConfigError,
    config_to_dict,
    config_with_overrides,
    load_config,
    overridden_keys,
    repeated_overrides,
)
from pacman_rl.rl import checkpoint as ckpt
from pacman_rl.rl.checkpoint import RESUME_FORMAT, RESUME_LIMIT_BYTES, compact_checkpoint, expand_checkpoint  # noqa: F401
from pacman_rl.rl.console import (  # noqa: F401
    CURVE_FIELDS,
    CURVE_RATES,
    Progress,
    drop_curve_rows_after,
    learning_curve_values,
    quiet_stdout,
)
from pacman_rl.rl.learners import (  # noqa: F401
    LEARNERS,
    amp_config,
    cpu_sized,
    cpu_sizing_hint,
    env_options,
    replay_capacity,
    replay_note,
    rsl_rl_config,
)
from pacman_rl.rl.run_record import (
    check_quickly,
    config_changes,
    holds_run,
    invocation_args,
    record_beside,
    resume_command,
    source_of,
    write_record,
)
from pacman_rl.rl.runner import BudgetSpent, PacmanRunner  # noqa: F401

_Progress = Progress  # the names tests and scripts used before the split
_BudgetSpent = BudgetSpent

CPU_WORLDS = 64
"""Worlds trained on a CPU when the user did not choose ``env.num_envs`` (8192 CPU worlds take
minutes per iteration and gigabytes of memory)."""
BUILD_NOTE = "a first run on a machine compiles Warp's kernels, about a minute; later runs reuse them"


def _rank() -> int:
    return int(os.getenv("RANK", "0"))


def _say(line: str) -> None:
    if _rank() == 0:
        print(line, flush=True)


def _check_teacher(cfg: Config) -> None:
    """One-line errors for a teacher that cannot teach this student (``train.distill.teacher``)."""
    from pacman_rl.rl.distill import teacher_metadata

    teacher = cfg.train.distill.teacher
    meta = teacher_metadata(teacher)
    if meta.get("perception") != "state":
        raise ConfigError(f"train.distill.teacher {teacher}: a teacher must be a state-oracle policy, "
                          f"this one has perception {meta.get('perception')!r}")
    if cfg.env.perception == "state":
        raise ConfigError(f"train.distill.teacher {teacher}: the student is a state-oracle cell too (env.perception "
                          "= state); DAgger distils a state teacher into a camera student (fixed_camera or gimbal)")
    if meta.get("barrier") != cfg.env.barrier:
        raise ConfigError(f"train.distill.teacher {teacher}: trained with barrier {meta.get('barrier')!r}, "
                          f"the student's cell has {cfg.env.barrier!r} (distil within one barrier mode)")
    if cfg.env.task != "dodge":
        raise ConfigError("train.distill.teacher: only dodge cells are distilled")


def _device_for_rank(cfg: Config) -> Config:
    """Per-process device and seed under torchrun (rank r → cuda:r, seed + r)."""
    local = int(os.getenv("LOCAL_RANK", "0"))
    if int(os.getenv("WORLD_SIZE", "1")) > 1 and cfg.device in ("auto", "cuda") and torch.cuda.is_available():
        torch.cuda.set_device(local)
    return dataclasses.replace(cfg, seed=cfg.seed + _rank())


def _refuse_existing(out: Path, resume: Path | None, force: bool) -> None:
    """A run directory that already holds a run is only written again with --resume or --force."""
    if not holds_run(out) or resume is not None:
        return
    if not force:
        if (out / "latest.pt").is_file():
            raise FileExistsError(f"run directory {out} already holds a run: pass --resume {out / 'latest.pt'} "
                                  "to continue it, or --force to start over in it")
        raise FileExistsError(f"run directory {out} holds a run that saved no checkpoint: pass --force to start "
                              "over in it, or another --run-dir")
    _remove_run_files(out)


def _remove_run_files(out: Path) -> None:
    """What ``pacman-train`` writes into a run directory."""
    for path in [*out.glob("*.pt"), *out.glob("*.pt.tmp"), *out.glob("events.out.tfevents*"), out / "curve.csv",
                 out / "config.yaml"]:
        path.unlink(missing_ok=True)
    for folder in ("export", "git"):
        shutil.rmtree(out / folder, ignore_errors=True)


class StopRequest:
    """SIGINT / SIGTERM while training: the first asks to stop after the current iteration (and
    save), saying about how long that takes; a second abandons the iteration at once (the last
    finished one is saved first, where no checkpoint holds it yet), except while a checkpoint is
    being written, which finishes first."""

    def __init__(self, seconds_left=lambda: None):
        self.signal: int | None = None
        self.saving = False
        self.seconds_left = seconds_left
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, sig, frame) -> None:
        if self.signal is not None:
            if self.saving:
                _say("writing the checkpoint first, then stopping")
                return
            raise KeyboardInterrupt
        self.signal = sig
        left = self.seconds_left()
        when = "" if left is None or left < 1 else f", about {left:.0f} s from now"
        _say(f"stopping after this iteration{when} (Ctrl-C again abandons it)")

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


_StopRequest = StopRequest


def _resolve(config: str | None, overrides: list[str], loaded: dict | None, resume: Path | None,
             device_name: str | None) -> tuple[Config, dict | None, str | None, list[str], list[str]]:
    """The invocation's config, the run's config before it (None: a new run) and where that came
    from, the overrides ``pacman-train`` chose itself, and notes to print."""
    base, base_name, record = None, None, record_beside(resume) if resume is not None else None
    if loaded is not None:
        if record is not None:
            base, base_name = config_to_dict(load_config(record)), str(record)
        else:
            base, base_name = loaded.get("pacman_config"), f"the config saved in {resume}"
    if config is None:  # the run's own config, overrides on top
        if record is not None:
            return load_config(record, overrides), base, base_name, [], []
        try:
            return config_with_overrides(base or {}, overrides, base_name), base, base_name, [], []
        except ConfigError as err:
            raise ConfigError(f"{resume}: the config saved in it does not load in this version ({err}); pass --config "
                              "with the config it was trained with") from None
    cfg = load_config(config, overrides)
    chosen, notes, user = [], [], overridden_keys(overrides)
    if device_name == "cpu":
        where = "no CUDA device: training on the CPU" if cfg.device == "auto" else "device=cpu"
        if "env.num_envs" not in user:
            chosen.append(f"env.num_envs={CPU_WORLDS}")
            notes.append(f"{where} with {CPU_WORLDS} worlds instead of the config's {cfg.env.num_envs} (set "
                         "env.num_envs to choose)")
        elif cfg.device == "auto":
            notes.append(where)
        sized = cpu_sized(cfg, user)
        if sized:
            chosen += sized
            notes.append(f"{cfg.train.learner.upper()} on the CPU: CPU-sized {' '.join(sized)} instead of the "
                         "GPU-sized defaults (set them to choose)")
        if chosen:
            cfg = load_config(config, [*overrides, *chosen])
        hint = cpu_sizing_hint(cfg)
        if hint:
            notes.append(hint)
    return cfg, base, base_name, chosen, notes


def _default_run_dir(config: str | None, resume: Path | None) -> Path:
    """Resuming: the checkpoint's own run directory, where it is one; else a new timestamped one."""
    if resume is not None and ((resume.parent / "latest.pt").is_file() or record_beside(resume) is not None):
        return resume.parent
    stem = Path(config).stem if config is not None else resume.parent.name
    return PROJECT_ROOT / "runs" / stem / time.strftime("%Y%m%d-%H%M%S")


def train(config: str | None, overrides: list[str], run_dir: str | None = None, resume: str | None = None,
          force: bool = False, verbose: bool = False) -> Path:
    """Train and return the run directory (``config`` None: ``resume`` continues its run's config)."""
    started = time.monotonic()  # train.max_minutes covers building the env and compiling kernels too
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.envs.walk import WalkEnv
    from pacman_rl.sim.batched import resolve_device

    overrides = list(overrides)
    check_quickly(config, overrides, resume)
    resume_path = ckpt.resolve_resume(resume) if resume is not None else None
    loaded = ckpt.read_checkpoint(resume_path) if resume_path is not None else None
    device_name = resolve_device(load_config(config, overrides).device) if config is not None else None
    cfg, base, base_name, chosen, notes = _resolve(config, overrides, loaded, resume_path, device_name)
    notes = [*repeated_overrides(overrides), *notes]  # said, not refused: a later --set adds to a script's
    if device_name is None:
        device_name = resolve_device(cfg.device)
    if cfg.env.barrier == "joint_cbf_filter":
        raise ConfigError("env.barrier=joint_cbf_filter is evaluation-only: train with joint_cbf and "
                          "evaluate with the filter")
    if cfg.train.distill.teacher:
        _check_teacher(cfg)
    if cfg.env.handover.fraction > 0:  # before the env is built: a missing walk export is one line at once
        from pacman_rl.contract import resolve_export

        for walk in cfg.env.handover.walk_policy:
            resolve_export(walk, "env.handover.walk_policy")
    if cfg.train.init_actor and loaded is None:
        from pacman_rl.contract import resolve_export

        resolve_export(cfg.train.init_actor, "train.init_actor")
    if loaded is not None:
        ckpt.check_same_cell(resume_path, loaded, cfg)
        if cfg.train.max_iterations <= loaded["iter"] + 1:
            raise ConfigError(f"nothing to train: the checkpoint has {loaded['iter'] + 1} iterations done and "
                              f"train.max_iterations is {cfg.train.max_iterations} (raise it to go on: --set "
                              f"train.max_iterations=...)")
    changes = config_changes(base, config_to_dict(cfg)) if base is not None else []
    out = Path(run_dir) if run_dir else _default_run_dir(config, resume_path)
    if _rank() == 0:
        _refuse_existing(out, resume_path, force)
    cfg = _device_for_rank(cfg)
    if device_name == "cuda":  # TF32 tensor cores for the learners' float32 matrix products
        torch.set_float32_matmul_precision("high")
    hardware = torch.cuda.get_device_name() if device_name == "cuda" else "CPU"
    what = config if config is not None else f"{resume_path} (the run's config)"
    _say(f"pacman-train {what}: {cfg.train.learner.upper()} on {device_name} ({hardware}, "
         f"{torch.get_num_threads()} torch threads), {cfg.env.num_envs} worlds, run directory {out}")
    for note in notes:
        _say(note)
    if changes:
        _say(f"changed against {base_name}: {'; '.join(changes)}")
    with Progress(10.0 if _rank() == 0 else float("inf")) as progress, quiet_stdout(verbose):
        progress.set("building the environment", BUILD_NOTE)  # warp and rsl-rl print start-up notes
        env = (WalkEnv if cfg.env.task == "walk" else DodgeEnv)(cfg, **env_options(cfg))
        compile_note = progress.unshown(BUILD_NOTE)  # else the kernels the first step runs compile there
        progress.set(None)
    device = str(env.device)
    if device == "cuda:0" and torch.cuda.current_device() != 0:
        device = f"cuda:{torch.cuda.current_device()}"
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=str(out) if _rank() == 0 else None,
                          device=device, cfg=cfg, started=started, verbose=verbose)
    runner.compile_note = compile_note
    replay = replay_note(cfg, env)
    if replay:
        _say(replay)
    if loaded is None and cfg.train.init_actor:
        from pacman_rl.envs.observations import parked_ball_terms

        inputs = ckpt.warm_start_actor(runner.alg.get_policy(), cfg.train.init_actor, env.layout,
                                       parked_ball_terms(cfg))
        _say(f"actor warm-started from {cfg.train.init_actor}: {inputs} of its {env.num_actor_obs} inputs "
             f"(the critic from scratch, action noise {cfg.train.ppo.init_noise_std})")
    if loaded is not None:
        runner.load(str(resume_path), loaded=loaded)
        if hasattr(runner.alg, "critic_warmup"):  # the warm-up belongs to a run's first iterations
            runner.alg.critic_warmup = max(0, runner.alg.critic_warmup - runner.iterations_done)
        _say(f"resumed {resume_path}: {runner.iterations_done} iterations done, "
             f"{runner.logger.tot_timesteps:,} env steps so far")
        dropped = drop_curve_rows_after(out / "curve.csv", runner.iterations_done) if _rank() == 0 else 0
        if dropped:
            _say(f"{out / 'curve.csv'}: removed its {dropped} rows after iteration {runner.iterations_done} "
                 "(not saved; they are trained again)")
    created = not out.exists()
    with StopRequest(runner.seconds_left_in_iteration) as stop:
        runner.stop_request = stop
        try:
            if _rank() == 0:  # only now: a run that cannot start leaves no directory behind
                out.mkdir(parents=True, exist_ok=True)
                write_record(out, cfg, invocation_args(config, overrides, resume, run_dir), chosen, changes,
                             source_of(config) if config is not None else None)
            runner.learn(num_learning_iterations=cfg.train.max_iterations - runner.iterations_done,
                         init_at_random_ep_len=cfg.train.random_episode_start)
        except KeyboardInterrupt:
            _abandoned(out, runner.under_way or runner.iterations_done + 1, created)
            raise SystemExit(128 + (stop.signal or signal.SIGINT)) from None
    if device.startswith("cuda"):
        _say(f"peak GPU memory of the torch allocator: {torch.cuda.max_memory_allocated() / 2**30:.1f} GiB "
             "(warp's own buffers not counted)")
    if stop.signal is not None:  # saved and stopped, but stopped: not the exit code of a finished run
        _say(f"stopped after iteration {runner.iterations_done}; resume with: {resume_command(out / 'latest.pt')}")
        raise SystemExit(128 + stop.signal)
    return out


def _abandoned(out: Path, iteration: int, created: bool) -> None:
    """The line of a run abandoned by a second Ctrl-C (the runner saved the last finished
    iteration, where it had one); without any checkpoint, its files go."""
    latest = out / "latest.pt"
    if latest.is_file():
        saved = torch.load(latest, weights_only=False, map_location="cpu", mmap=True)["iter"] + 1
        _say(f"abandoned iteration {iteration} (not saved); latest.pt holds iteration {saved}; resume with: "
             f"{resume_command(latest)}")
        return
    if _rank() == 0:
        _remove_run_files(out)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
    _say(f"abandoned iteration {iteration} before the first checkpoint: nothing was saved"
         + (f", and run directory {out} is removed" if created else f", and its files in {out} are removed"))
