"""``pacman-train``: PPO (+ AMP) on DodgeEnv through rsl-rl-lib's ``OnPolicyRunner``.

Owns turning a ``Config`` into rsl-rl's runner configuration, the run directory, atomic
checkpoints (temp file + rename) with a ``latest.pt``, a policy export at every checkpoint, resume,
and the multi-process set-up (``torchrun``: one process per GPU over NCCL, or gloo on the CPU; each
process owns its own worlds and seed, rank 0 alone writes). The environment, the algorithm and the
exporter live in their own modules.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import shutil
import time
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner

from pacman_rl import PROJECT_ROOT
from pacman_rl.config import Config, ConfigError, config_to_dict, load_config
from pacman_rl.contract import atomic_write, export_policy, policy_metadata
from pacman_rl.envs.dodge import CURVE_COUNTS


def rsl_rl_config(cfg: Config, amp_obs_dim: int | None) -> dict:
    """The runner/algorithm/model dict rsl-rl-lib 5.5.1 expects, from our ``TrainCfg``."""
    t = cfg.train
    algorithm = {
        "class_name": "pacman_rl.rl.amp:AMPPPO" if t.amp else "PPO",
        "num_learning_epochs": t.num_learning_epochs,
        "num_mini_batches": t.num_mini_batches,
        "clip_param": t.clip_param,
        "gamma": t.gamma,
        "lam": t.lam,
        "entropy_coef": t.entropy_coef,
        "learning_rate": t.learning_rate,
        "max_grad_norm": t.max_grad_norm,
        "desired_kl": t.desired_kl,
        "schedule": "adaptive",
    }
    if t.amp:
        algorithm["amp_cfg"] = {
            "obs_dim": amp_obs_dim, "motion_dir": t.motion_dir or None, "task_share": t.amp_task_share,
            "style_weight": cfg.env.rewards.amp_style, "hidden_dims": list(t.amp_hidden_dims),
            "weight_decay": list(t.amp_weight_decay), "learning_rate": t.amp_learning_rate,
            "grad_penalty": t.amp_grad_penalty, "replay_size": t.amp_replay_size,
            "pairs_per_iteration": t.amp_pairs_per_env * cfg.env.num_envs, "num_batches": t.amp_num_batches,
        }
    model = lambda dims: {"class_name": "MLPModel", "hidden_dims": list(dims), "activation": t.activation,  # noqa: E731
                          "obs_normalization": True}
    actor = dict(model(t.actor_hidden_dims), distribution_cfg={"class_name": "GaussianDistribution",
                                                                 "init_std": t.init_noise_std,
                                                                 "std_range": [t.min_action_std, 1e6]})
    runner = {"num_steps_per_env": t.num_steps_per_env, "save_interval": t.save_interval, "logger": "tensorboard",
              "check_for_nan": True}
    if t.teacher:  # DAgger: the student has the actor's network and observation, the teacher is an export
        from pacman_rl.rl.distill import resolve_teacher

        return {
            **runner,
            "obs_groups": {"student": ["actor"], "teacher": ["teacher"]},
            "algorithm": {"class_name": "pacman_rl.rl.distill:DAgger", "num_learning_epochs": t.distill_epochs,
                          "gradient_length": 1, "learning_rate": t.distill_learning_rate,
                          "max_grad_norm": t.max_grad_norm, "loss_type": "mse",
                          "mix_iterations": t.teacher_mix_iterations},
            "student": actor,
            "teacher": {"class_name": "pacman_rl.rl.distill:TeacherPolicy", "path": str(resolve_teacher(t.teacher))},
        }
    return {
        **runner,
        "obs_groups": {"actor": ["actor"], "critic": ["critic"]},  # asymmetric actor-critic
        "algorithm": algorithm,
        "actor": actor,
        "critic": model(t.critic_hidden_dims),
    }


def _quiet_stdout(verbose: bool):
    """A context that swallows library prints on stdout unless ``verbose``."""
    import contextlib
    import io

    return contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())


class _BudgetSpent(Exception):
    """Raised after an iteration's logging once ``train.max_minutes`` has passed (or, with an
    argument, once a stop was requested): training saves and ends."""


CURVE_RATES = {
    "dodge/success_rate": ("curve/survived", "curve/resolved"),
    "dodge/throw_hit_rate": ("curve/hits", "curve/resolved"),
    "dodge/throw_fall_rate": ("curve/falls", "curve/resolved"),
    "barrier/clearance_during_throws": ("curve/clearance_sum", "curve/throw_steps"),
    "barrier/link_cbf_during_throws": ("curve/barrier_sum", "curve/throw_steps"),
}
"""Per-iteration learning-curve values: ratio of two per-step sums the env logs (``CURVE_COUNTS``)
over the iteration. Over the throws resolved in the iteration (hit, fall, or survived the trial
window): the dodge success, hit and fall rates; over the steps with a live ball: the mean minimum
link clearance (m) and the mean Link-CBF value."""
AMP_STATS = ("amp_style_reward", "amp_task_reward", "amp_style_share")
CURVE_FIELDS = ("iteration", "env_steps", "train_seconds", "wall_seconds", "throws_resolved",
                *(k.split("/")[1] for k in CURVE_RATES), "mean_reward", "mean_episode_length", "style_share",
                "collect_seconds", "learn_seconds")
"""Columns of ``curve.csv`` (one row per iteration, appended across resumes)."""


def learning_curve_values(ep_extras: list[dict]) -> dict[str, float]:
    """Turn the env's per-step ``curve/*`` sums of one iteration into ``CURVE_RATES`` (NaN where the
    iteration resolved no throw) and ``dodge/throws_resolved``; removes the raw sums from
    ``ep_extras`` so they are not logged as per-step means."""
    if not ep_extras or CURVE_COUNTS[0] not in ep_extras[0]:
        return {}
    stacked = torch.stack([torch.stack([torch.as_tensor(e.pop(k), dtype=torch.float32).cpu() for k in CURVE_COUNTS])
                           for e in ep_extras])
    total = dict(zip(CURVE_COUNTS, stacked.sum(0).tolist()))
    out = {"dodge/throws_resolved": total["curve/resolved"]}
    for key, (num, den) in CURVE_RATES.items():
        out[key] = total[num] / total[den] if total[den] > 0 else math.nan
    return out


class PacmanRunner(OnPolicyRunner):
    """``OnPolicyRunner`` with atomic checkpoints, ``latest.pt``, exports, a wall-clock budget,
    learning curves (console, tensorboard, ``curve.csv``), step and time counters that survive a
    resume, and gloo on the CPU."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None, device: str, cfg: Config,
                 started: float | None = None, verbose: bool = False):
        """``started``: ``time.monotonic()`` at which ``train.max_minutes`` began (default: now)."""
        self.pacman_cfg = cfg
        self.verbose = verbose
        self.stop_request = None
        """Set by ``train``: a ``_StopRequest`` whose signal ends training after an iteration."""
        self.started = time.monotonic() if started is None else started
        budget_s = 60.0 * cfg.train.max_minutes
        self.deadline = self.started + budget_s if budget_s > 0 else None
        self.wall_before = 0.0
        """Wall-clock seconds of earlier invocations of this run (restored on resume)."""
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        # the git state of this project (not of the installed rsl-rl) goes with each run, quietly
        self.logger.git_status_repos = [str(PROJECT_ROOT)] if (PROJECT_ROOT / ".git").exists() else []
        init_writer = self.logger.init_logging_writer

        def quiet_init_writer():
            with _quiet_stdout(verbose):
                init_writer()

        self.logger.init_logging_writer = quiet_init_writer
        self._progress_steps()

    progress_every_s = 10.0
    """Seconds between progress lines while an iteration collects (long CPU iterations; a GPU
    iteration is over long before the first)."""

    def _progress_steps(self) -> None:
        """Count the collected steps of each iteration and print a progress line at most every
        ``progress_every_s`` seconds."""
        step = self.alg.process_env_step
        per_iteration = self.cfg["num_steps_per_env"]
        state = {"k": 0, "start": time.monotonic(), "shown": time.monotonic()}

        def counted(*args, **kwargs):
            if state["k"] == 0:
                state["start"] = state["shown"] = time.monotonic()
            step(*args, **kwargs)
            state["k"] = (state["k"] + 1) % per_iteration
            now = time.monotonic()
            if state["k"] and now - state["shown"] >= self.progress_every_s:
                state["shown"] = now
                rate = state["k"] * self.env.num_envs / (now - state["start"])
                eta = (per_iteration - state["k"]) * self.env.num_envs / rate
                print(f"  iteration {self.current_learning_iteration + 1}: collecting, step {state['k']}/"
                      f"{per_iteration}, {rate:,.0f} env steps/s, ETA {eta:.0f} s", flush=True)

        self.alg.process_env_step = counted

    def _configure_multi_gpu(self) -> None:
        world = int(os.getenv("WORLD_SIZE", "1"))
        if world > 1 and not str(self.device).startswith("cuda"):
            self.gpu_world_size, self.is_distributed = world, True
            self.gpu_local_rank = int(os.getenv("LOCAL_RANK", "0"))
            self.gpu_global_rank = int(os.getenv("RANK", "0"))
            self.cfg["multi_gpu"] = {"global_rank": self.gpu_global_rank, "local_rank": self.gpu_local_rank,
                                     "world_size": world}
            if not torch.distributed.is_initialized():
                torch.distributed.init_process_group(backend="gloo", rank=self.gpu_global_rank, world_size=world)
            return
        super()._configure_multi_gpu()

    @property
    def wall_seconds(self) -> float:
        """Wall-clock seconds of this run so far, earlier invocations included."""
        return self.wall_before + time.monotonic() - self.started

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        log = self.logger.log

        def log_with_curves(**kwargs):
            logger = self.logger
            curve = learning_curve_values(logger.ep_extras)
            losses = kwargs["loss_dict"]
            curve.update({f"amp/{k.removeprefix('amp_')}": losses.pop(k) for k in AMP_STATS if k in losses})
            if logger.ep_extras:
                logger.ep_extras[0].update(curve)
            log(**kwargs)
            if logger.writer is not None:
                self._append_curve(kwargs, curve)
            if self.stop_request is not None and self.stop_request.signal is not None:
                raise _BudgetSpent("interrupted")
            if self.deadline is not None:
                spent = torch.tensor([float(time.monotonic() >= self.deadline)], device=self.device)
                if self.is_distributed:  # every rank stops at the same iteration
                    torch.distributed.all_reduce(spent, op=torch.distributed.ReduceOp.MAX)
                if spent.item():
                    raise _BudgetSpent

        self.logger.log = log_with_curves
        try:
            super().learn(num_learning_iterations, init_at_random_ep_len)
        except _BudgetSpent as stop:
            if self.logger.writer is not None:
                self.save(os.path.join(self.logger.log_dir, f"model_{self.current_learning_iteration}.pt"))
                self.logger.stop_logging_writer()
            if not stop.args:
                print(f"train.max_minutes={self.pacman_cfg.train.max_minutes:g} reached after iteration "
                      f"{self.current_learning_iteration}", flush=True)
        finally:
            self.logger.log = log

    def _append_curve(self, kwargs: dict, curve: dict) -> None:
        """One row of ``curve.csv`` in the run directory (header written with the first row)."""
        logger = self.logger
        mean = lambda buf: sum(buf) / len(buf) if len(buf) else math.nan  # noqa: E731
        row = {"iteration": kwargs["it"], "env_steps": logger.tot_timesteps, "train_seconds": round(logger.tot_time, 3),
               "wall_seconds": round(self.wall_seconds, 3), "throws_resolved": curve.get("dodge/throws_resolved", 0),
               **{k.split("/")[1]: curve.get(k, math.nan) for k in CURVE_RATES},
               "mean_reward": mean(logger.rewbuffer), "mean_episode_length": mean(logger.lenbuffer),
               "style_share": curve.get("amp/style_share", math.nan),
               "collect_seconds": round(kwargs["collect_time"], 4), "learn_seconds": round(kwargs["learn_time"], 4)}
        path = Path(logger.log_dir) / "curve.csv"
        new = not path.is_file()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row)

    def save(self, path: str, infos: dict | None = None) -> None:
        """``path`` (the full checkpoint), ``latest.pt`` (its copy), ``resume.pt`` (the compact
        resume file) and the exports, each written to a temporary name and renamed."""
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        saved["infos"] = infos
        saved["pacman_config"] = config_to_dict(self.pacman_cfg)
        saved["counters"] = {"env_steps": self.logger.tot_timesteps, "train_seconds": self.logger.tot_time,
                             "wall_seconds": self.wall_seconds}
        saved["learning_rate"] = float(self.alg.learning_rate)
        path = Path(path)
        atomic_write(path, lambda p: torch.save(saved, p))
        atomic_write(path.with_name("latest.pt"), lambda p: shutil.copyfile(path, p))
        atomic_write(path.with_name("resume.pt"), lambda p: torch.save(compact_checkpoint(saved), p))
        meta = policy_metadata(self.pacman_cfg, self.env.layout, self.env.num_actor_obs, self.current_learning_iteration)
        actor = self.alg.get_policy()
        export_policy(actor, path.parent / "export" / path.stem, meta)
        export_policy(actor, path.parent / "export", meta)  # the latest checkpoint's export, kept current

    def _check_shapes(self, path, loaded: dict) -> None:
        """One line naming the group, the tensor and both shapes when a checkpoint's weights do
        not fit this run's models (e.g. a camera cell's checkpoint resumed into a state cell)."""
        saved = self.alg.save()
        for group, state in saved.items():
            if not group.endswith("_state_dict") or group.endswith("optimizer_state_dict") or group not in loaded:
                continue
            for name, here in state.items():
                there = loaded[group].get(name)
                if torch.is_tensor(here) and torch.is_tensor(there) and there.shape != here.shape:
                    what = group.removesuffix("_state_dict")
                    raise ValueError(f"checkpoint {path} does not fit this config: {what} {name} has shape "
                                     f"{tuple(there.shape)} in the checkpoint, {tuple(here.shape)} here "
                                     f"(trained for {loaded.get('pacman_config', {}).get('env', {}).get('perception', '?')} "
                                     f"perception, this run has {self.pacman_cfg.env.perception})")

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None):
        """A full checkpoint or a compact ``resume.pt`` (then without optimiser state: the
        optimisers start afresh at the saved learning rate)."""
        try:
            loaded = torch.load(path, weights_only=False, map_location=map_location)
        except Exception as err:  # noqa: BLE001 - truncated, not a torch file, ...
            raise ValueError(f"cannot read checkpoint {path}: {type(err).__name__}: "
                             f"{str(err).strip().splitlines()[0] if str(err).strip() else ''}") from None
        if loaded.get("format") == RESUME_FORMAT:
            loaded = expand_checkpoint(loaded)
            if load_cfg is None:
                load_cfg = {k.removesuffix("_state_dict"): True for k in loaded if k.endswith("_state_dict")}
                load_cfg.update(iteration=True, optimizer=False)
        self._check_shapes(path, loaded)
        try:
            resumed = self.alg.load(loaded, load_cfg, strict)
        except (RuntimeError, KeyError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(f"checkpoint {path} does not fit this config: {first}") from None
        if resumed:
            self.current_learning_iteration = loaded["iter"]
        if "learning_rate" in loaded and hasattr(self.alg, "optimizer"):
            self.alg.learning_rate = loaded["learning_rate"]
            for group in self.alg.optimizer.param_groups:
                group["lr"] = loaded["learning_rate"]
        counters = loaded.get("counters", {})
        self.logger.tot_timesteps = int(counters.get("env_steps", 0))
        self.logger.tot_time = float(counters.get("train_seconds", 0.0))
        self.wall_before = float(counters.get("wall_seconds", 0.0))
        return loaded["infos"]


RESUME_FORMAT = "pacman_rl.resume/1"
RESUME_LIMIT_BYTES = 5 * 2**20
"""A compact resume file stays under this (5 MiB), so every trained cell can live in the repo."""


def _is_normaliser(key: str) -> bool:
    return "normalizer" in key or "normalization" in key


def compact_checkpoint(saved: dict) -> dict:
    """The resume file of a full checkpoint: every model weight in fp16 (observation normalisers
    and integer buffers unchanged), optimiser states left out (a resumed run restarts Adam at the
    saved learning rate; with them a grid cell would take about twice the 5 MiB), the rest
    (iteration, counters, learning rate, config) as is. About 4 MB for a grid cell with its
    discriminator."""
    out = {"format": RESUME_FORMAT}
    for key, value in saved.items():
        if key.endswith("optimizer_state_dict"):
            continue
        if key.endswith("_state_dict"):
            value = {k: v.half() if v.is_floating_point() and not _is_normaliser(k) else v
                     for k, v in value.items()}
        out[key] = value
    return out


def expand_checkpoint(compact: dict) -> dict:
    """The inverse of ``compact_checkpoint`` up to fp16 rounding: fp32 weights again."""
    return {key: ({k: v.float() if v.dtype == torch.float16 else v for k, v in value.items()}
                  if key.endswith("_state_dict") else value)
            for key, value in compact.items() if key != "format"}


def _check_teacher(cfg: Config) -> None:
    """One-line errors for a teacher that cannot teach this student (``train.teacher``)."""
    from pacman_rl.rl.distill import teacher_metadata

    meta = teacher_metadata(cfg.train.teacher)
    if meta.get("perception") != "state":
        raise ConfigError(f"train.teacher {cfg.train.teacher}: a teacher must be a state-oracle policy, "
                          f"this one has perception {meta.get('perception')!r}")
    if meta.get("barrier") != cfg.env.barrier:
        raise ConfigError(f"train.teacher {cfg.train.teacher}: trained with barrier {meta.get('barrier')!r}, "
                          f"the student's cell has {cfg.env.barrier!r} (distil within one barrier mode)")
    if cfg.env.task != "dodge":
        raise ConfigError("train.teacher: only dodge cells are distilled")


def _device_for_rank(cfg: Config) -> Config:
    """Per-process device and seed under torchrun (rank r → cuda:r, seed + r)."""
    rank = int(os.getenv("RANK", "0"))
    local = int(os.getenv("LOCAL_RANK", "0"))
    device = cfg.device
    if int(os.getenv("WORLD_SIZE", "1")) > 1 and device in ("auto", "cuda") and torch.cuda.is_available():
        torch.cuda.set_device(local)
    return dataclasses.replace(cfg, seed=cfg.seed + rank, device=device)


CPU_WORLDS = 64
"""Worlds trained when no CUDA device is found and the user did not choose ``env.num_envs``
(8192 CPU worlds take minutes per iteration and gigabytes of memory)."""


def _refuse_existing(out: Path, resume: str | None, force: bool) -> None:
    """A run directory that already holds a run is only written again with --resume or --force."""
    held = out.is_dir() and (any(out.glob("*.pt")) or any(out.glob("events.out.tfevents*")))
    if not held or resume is not None:
        return
    if not force:
        raise FileExistsError(f"run directory {out} already holds a run: pass --resume {out / 'latest.pt'} "
                              "to continue it, or --force to start over in it")
    for path in [*out.glob("*.pt"), *out.glob("events.out.tfevents*"), out / "curve.csv"]:
        path.unlink(missing_ok=True)
    shutil.rmtree(out / "export", ignore_errors=True)


class _StopRequest:
    """SIGINT / SIGTERM while training: the first asks to stop after the current iteration (and
    save); a second abandons the iteration at once (the last checkpoint stays as it is)."""

    def __init__(self):
        self.signal: int | None = None
        self._previous = {}

    def __enter__(self):
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, sig, frame) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = sig
        print("stopping after this iteration (again to abandon it)", flush=True)

    def __exit__(self, *exc) -> None:
        import signal

        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def train(config: str, overrides: list[str], run_dir: str | None = None, resume: str | None = None,
          force: bool = False, verbose: bool = False) -> Path:
    """Train and return the run directory."""
    started = time.monotonic()  # train.max_minutes covers building the env and compiling kernels too
    from pacman_rl.config import overridden_keys
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.envs.walk import WalkEnv
    from pacman_rl.sim.batched import resolve_device

    cfg = load_config(config, overrides)
    if cfg.env.barrier == "joint_cbf_filter":
        raise ConfigError("env.barrier=joint_cbf_filter is evaluation-only: train with joint_cbf and "
                          "evaluate with the filter")
    if resume is not None and not Path(resume).is_file():
        raise FileNotFoundError(f"checkpoint not found: {resume}")
    if cfg.train.teacher:
        _check_teacher(cfg)
    rank = int(os.getenv("RANK", "0"))
    stem = Path(config).stem
    out = Path(run_dir) if run_dir else PROJECT_ROOT / "runs" / stem / time.strftime("%Y%m%d-%H%M%S")
    if rank == 0:
        _refuse_existing(out, resume, force)
    device_name = resolve_device(cfg.device)
    note = None
    if device_name == "cpu" and cfg.device == "auto":
        note = "no CUDA device: training on the CPU"
        if "env.num_envs" not in overridden_keys(overrides):
            cfg.env.num_envs = CPU_WORLDS
            note += f" with {CPU_WORLDS} worlds instead of the config's (set env.num_envs to choose)"
    cfg = _device_for_rank(cfg)
    hardware = torch.cuda.get_device_name() if device_name == "cuda" else "CPU"
    print(f"pacman-train {config}: {device_name} ({hardware}), {cfg.env.num_envs} worlds, run directory {out}",
          flush=True)
    if note:
        print(note, flush=True)
    with _quiet_stdout(verbose):  # rsl-rl prints its model summaries and git notes
        env = (WalkEnv if cfg.env.task == "walk" else DodgeEnv)(cfg, amp_features=cfg.train.amp and not cfg.train.teacher)
        device = str(env.device)
        if device == "cuda:0" and torch.cuda.current_device() != 0:
            device = f"cuda:{torch.cuda.current_device()}"
        if rank == 0:
            out.mkdir(parents=True, exist_ok=True)
        amp_dim = env.amp_obs_dim if env.amp else None
        runner = PacmanRunner(env, rsl_rl_config(cfg, amp_dim), log_dir=str(out) if rank == 0 else None,
                              device=device, cfg=cfg, started=started, verbose=verbose)
    if resume is not None:
        runner.load(resume, map_location=device)
        print(f"resumed {resume}: iteration {runner.current_learning_iteration}, "
              f"{runner.logger.tot_timesteps:,} env steps so far", flush=True)
        runner.current_learning_iteration += 1  # the saved iteration is complete
    remaining = cfg.train.max_iterations - runner.current_learning_iteration
    if remaining > 0:
        with _StopRequest() as stop:
            runner.stop_request = stop
            try:
                runner.learn(num_learning_iterations=remaining, init_at_random_ep_len=cfg.train.random_episode_start)
            except KeyboardInterrupt:
                latest = out / "latest.pt"
                print(f"abandoned iteration {runner.current_learning_iteration + 1}; "
                      + (f"resume with: pacman-train --config {config} --run-dir {out} --resume {latest}"
                         if latest.is_file() else "no checkpoint was written yet"), flush=True)
                raise SystemExit(130) from None
        if stop.signal is not None:
            print(f"stopped after iteration {runner.current_learning_iteration}; resume with: pacman-train "
                  f"--config {config} --run-dir {out} --resume {out / 'latest.pt'}", flush=True)
    return out
