"""``pacman-train``: one runner for every learner (PPO, SAC, DAgger) on DodgeEnv / WalkEnv.

Owns turning a ``Config`` into rsl-rl-lib 6.1's runner configuration (``LEARNERS``: one builder
per learner, no branches elsewhere), the training loop (collection, update, a console line per
iteration and progress lines inside long phases, learning curves in tensorboard and
``curve.csv``, a wall-clock budget, stop requests), the run directory, atomic checkpoints (temp
file + rename) with ``latest.pt``, the compact ``resume.pt``, a policy export at every
checkpoint, resume, and the multi-process set-up (``torchrun``: one process per GPU over NCCL, or
gloo on the CPU; each process owns its own worlds and seed, rank 0 alone writes). The learners
live in ``rl/amp.py`` and ``rl/distill.py``, the environment and the exporter in their modules.

Iterations are counted one way everywhere a user sees them: "iteration n" is the n-th completed
iteration (1-based), ``model_<n>.pt`` is saved after it, ``curve.csv`` and ``policy.json`` carry n.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import math
import os
import shutil
import statistics
import threading
import time
import warnings
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils import find_nonfinite, raise_if_nonfinite

from pacman_rl import PROJECT_ROOT
from pacman_rl.config import Config, ConfigError, config_to_dict, load_config
from pacman_rl.contract import atomic_write, export_policy, policy_metadata
from pacman_rl.envs.dodge import CURVE_COUNTS
from pacman_rl.envs.observations import CRITIC_GROUPS

# ---------------------------------------------------------------------------- runner configuration


def _model(cfg: Config, dims, **extra) -> dict:
    t = cfg.train
    return {"class_name": "MLPModel", "hidden_dims": list(dims), "activation": t.activation, "obs_normalization": True,
            **extra}


def amp_config(cfg: Config, obs_dim: int, num_envs: int, num_steps: int) -> dict:
    """The ``amp_cfg`` argument of the AMP learners (``rl/amp.py``) for ``obs_dim`` features per
    state, ``num_envs`` worlds and iterations of ``num_steps`` control steps."""
    a = cfg.train.amp
    return {"obs_dim": obs_dim, "motion_dir": cfg.env.motion_dir or None, "task_share": a.task_share,
            "style_weight": cfg.env.rewards.amp_style, "hidden_dims": list(a.hidden_dims),
            "weight_decay": list(a.weight_decay), "learning_rate": a.learning_rate, "grad_penalty": a.grad_penalty,
            "max_grad_norm": a.max_grad_norm, "replay_size": a.replay_size,
            "pairs_per_iteration": max(1, round(a.pairs_per_step * num_envs * num_steps)), "num_batches": a.num_batches}


def _ppo(cfg: Config, env) -> dict:
    p = cfg.train.ppo
    algorithm = {"class_name": "pacman_rl.rl.amp:AMPPPO" if env.amp else "pacman_rl.rl.ppo:PacmanPPO",
                 "num_learning_epochs": p.num_learning_epochs, "num_mini_batches": p.num_mini_batches,
                 "clip_param": p.clip_param, "gamma": p.gamma, "lam": p.lam, "entropy_coef": p.entropy_coef,
                 "learning_rate": p.learning_rate, "max_grad_norm": p.max_grad_norm, "desired_kl": p.desired_kl,
                 "schedule": "adaptive"}
    if env.amp:
        algorithm["amp_cfg"] = amp_config(cfg, env.amp_obs_dim, env.num_envs, cfg.train.num_steps_per_env)
    return {"obs_groups": {"actor": ["actor"], "critic": list(CRITIC_GROUPS)},  # asymmetric actor-critic
            "algorithm": algorithm, "actor": _gaussian_actor(cfg, env),
            "critic": _model(cfg, cfg.train.critic_hidden_dims)}


def _gaussian_actor(cfg: Config, env) -> dict:
    """PPO's actor (and the DAgger student, which has its network): a Gaussian with the std floor,
    on an MLP or (``train.actor_network=conv``) the depth encoder of ``rl/models.py``."""
    p, t = cfg.train.ppo, cfg.train
    actor = _model(cfg, t.actor_hidden_dims, distribution_cfg={
        "class_name": "GaussianDistribution", "init_std": p.init_noise_std, "std_range": [p.min_action_std, 1e6]})
    if t.actor_network == "conv":
        from pacman_rl.contract import DEPTH_SLOT, FRAME_H, FRAME_W

        depth = env.layout[DEPTH_SLOT]
        actor.update(class_name="pacman_rl.rl.models:DepthConvModel", depth_start=depth.start, frames=depth.frames,
                     height=FRAME_H, width=FRAME_W, channels=list(t.conv_channels), latent=t.conv_latent)
    return actor


def replay_capacity(cfg: Config, num_envs: int) -> int:
    """Transitions the SAC replay holds in all."""
    return cfg.train.sac.replay_per_world * num_envs


def _sac(cfg: Config, env) -> dict:
    s = cfg.train.sac
    cuda = str(env.device).startswith("cuda")
    reach = [s.action_bound * float(r) for r in env.action_reach]  # the squashed actions' span per joint
    network = {}
    if s.network == "residual":  # batch norm normalises the inputs (FlashSAC): no running normaliser
        network = {"network_cfg": {"class_name": "rsl_rl.modules.mlp:ResidualMLP", "hidden_dim": s.residual_width},
                   "obs_normalization": False}
    actor = _model(cfg, cfg.train.actor_hidden_dims, distribution_cfg={
        "class_name": "SquashedGaussianDistribution",
        "action_range": [[-r for r in reach], reach]}, **network)
    critic = dict(_model(cfg, cfg.train.critic_hidden_dims, **network), class_name="QMLPModel")
    capacity = replay_capacity(cfg, env.num_envs)
    algorithm = {
        "class_name": "pacman_rl.rl.amp:AMPSAC" if env.amp else "SAC",
        "num_updates": s.updates_per_step * s.num_steps_per_env, "batch_size": s.batch_size,
        "num_return_steps": s.num_return_steps, "gamma": s.gamma, "tau": s.tau,
        "actor_update_interval": s.actor_update_interval,
        "num_warmup_transitions": min(s.num_warmup_transitions, capacity // 2),  # a small replay still learns
        "actor_learning_rate": s.actor_learning_rate, "critic_learning_rate": s.critic_learning_rate,
        "alpha_learning_rate": s.alpha_learning_rate, "max_grad_norm": s.max_grad_norm or None,
        "weight_decay": s.weight_decay, "init_alpha": s.init_alpha, "target_entropy_std": s.target_entropy_std,
        "critic_loss_type": s.critic_loss, "num_bins": s.num_bins, "value_range": list(s.value_range),
        "reward_normalization": s.reward_normalization, "reward_normalization_max_return": s.max_return,
        "exploration_type": s.exploration, "noise_repeat_exponent": s.noise_repeat_exponent,
        "max_noise_repeat_steps": s.max_noise_repeat_steps, "use_mixed_precision": s.mixed_precision and cuda,
        "use_cuda_graph": s.cuda_graph and cuda, "num_critics": s.num_critics, "replay_buffer_capacity": capacity,
    }
    if s.symmetry:
        algorithm["symmetry_cfg"] = {"data_augmentation_func": "pacman_rl.rl.symmetry:data_augmentation",
                                     "use_data_augmentation": True}
    if env.amp:
        algorithm["amp_cfg"] = amp_config(cfg, env.amp_obs_dim, env.num_envs, cfg.train.num_steps_per_env)
    return {"obs_groups": {"actor": ["actor"], "critic": list(CRITIC_GROUPS)},
            "algorithm": algorithm, "actor": actor, "critic": critic}


def _dagger(cfg: Config, env) -> dict:
    """The student has the actor's network and observation, the teacher is an export."""
    from pacman_rl.rl.distill import resolve_teacher

    d = cfg.train.distill
    return {"obs_groups": {"student": ["actor"], "teacher": ["teacher"]},
            "algorithm": {"class_name": "pacman_rl.rl.distill:DAgger", "learning_rate": d.learning_rate,
                          "max_grad_norm": d.max_grad_norm, "loss_type": "mse", "mix_iterations": d.mix_iterations,
                          "dataset_size": d.dataset_size, "batch_size": d.batch_size, "reuse": d.reuse,
                          "final_learning_rate": d.final_learning_rate, "decay_iterations": d.decay_iterations},
            "student": _gaussian_actor(cfg, env),
            "teacher": {"class_name": "pacman_rl.rl.distill:TeacherPolicy", "path": str(resolve_teacher(d.teacher))}}


LEARNERS = {"ppo": _ppo, "sac": _sac, "dagger": _dagger}
"""``TrainCfg.learner`` → the builder of its rsl-rl runner configuration."""


def rsl_rl_config(cfg: Config, env) -> dict:
    """The runner/algorithm/model dict rsl-rl-lib 6.1 expects, for the learner ``cfg`` selects."""
    return {"num_steps_per_env": cfg.train.num_steps_per_env, "save_interval": cfg.train.save_interval,
            "logger": "tensorboard", "check_for_nan": True, **LEARNERS[cfg.train.learner](cfg, env)}


def env_options(cfg: Config) -> dict:
    """What the learner needs of the environment: AMP features, terminal observations (SAC)."""
    return {"amp_features": cfg.train.amp.enabled and cfg.train.learner != "dagger",
            "final_obs": cfg.train.learner == "sac"}


# ---------------------------------------------------------------------------- learning curves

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
CURVE_FIELDS = ("iteration", "env_steps", "train_seconds", "wall_seconds", "throws_resolved",
                *(k.split("/")[1] for k in CURVE_RATES), "mean_reward", "mean_episode_length", "style_share",
                "collect_seconds", "learn_seconds")
"""Columns of ``curve.csv`` (one row per iteration, appended across resumes; ``iteration`` is
the count of completed iterations)."""


def learning_curve_values(ep_extras: list[dict]) -> dict[str, float]:
    """Turn the env's per-step ``curve/*`` sums of one iteration into ``CURVE_RATES`` (NaN where the
    iteration resolved no throw) and ``dodge/throws_resolved``; removes the raw sums from
    ``ep_extras`` so they are not logged as per-step means."""
    if not ep_extras or CURVE_COUNTS[0] not in ep_extras[0]:
        return {}
    stacked = torch.stack([torch.stack([torch.as_tensor(e.pop(k), dtype=torch.float32) for k in CURVE_COUNTS])
                           for e in ep_extras])
    total = dict(zip(CURVE_COUNTS, stacked.sum(0).cpu().tolist()))
    out = {"dodge/throws_resolved": total["curve/resolved"]}
    for key, (num, den) in CURVE_RATES.items():
        out[key] = total[num] / total[den] if total[den] > 0 else math.nan
    return out


def _quiet_stdout(verbose: bool):
    """A context that swallows library prints on stdout unless ``verbose``."""
    return contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())


def _duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.0f}%"


class _Progress:
    """A background line every ``every_s`` seconds while one phase of an iteration (collecting or
    learning) lasts longer than that; the training loop only names the phase (``set``)."""

    def __init__(self, every_s: float, clock=time.monotonic):
        self.every_s = every_s
        self.clock = clock
        self.phase: str | None = None
        self.since = self.shown = clock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def set(self, phase: str | None) -> None:
        self.phase, self.since = phase, self.clock()

    def poll(self) -> str | None:
        """The line due now, if any."""
        now, phase = self.clock(), self.phase
        if phase is None or now - self.since < self.every_s or now - self.shown < self.every_s:
            return None
        self.shown = now
        return f"  {phase}, {now - self.since:.0f} s so far"

    def _run(self) -> None:
        while not self._stop.wait(min(1.0, self.every_s)):
            line = self.poll()
            if line:
                print(line, flush=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


class _BudgetSpent(Exception):
    """Raised after an iteration's logging once ``train.max_minutes`` has passed (or, with an
    argument, once a stop was requested): training saves and ends."""


# ---------------------------------------------------------------------------- compact resume files

RESUME_FORMAT = "pacman_rl.resume/2"
OLD_RESUME_FORMATS = ("pacman_rl.resume/1",)
"""Earlier compact formats that still load (format 1: every weight in fp16, rsl-rl 5.5)."""
RESUME_LIMIT_BYTES = 5 * 2**20
"""A compact resume file stays under this (5 MiB), so every trained cell can live in the repo."""
ACTING_NETWORKS = ("actor_state_dict", "student_state_dict")
"""Kept in fp16: the policy a resumed run acts with. The other networks (critics, the
discriminator) are kept in int8 with a scale per output row; the next updates absorb the
rounding."""
REBUILT = {"target_critic_state_dict": "critic_state_dict"}
"""Left out of a resume file and rebuilt from another entry on load (SAC's target critics start
as copies of the critics)."""
DROPPED = ("teacher_state_dict",)
"""Left out: rebuilt by the run itself (DAgger's teacher is read from its export)."""


def _is_normaliser(key: str) -> bool:
    return "normalizer" in key or "normalization" in key


def _int8(w: torch.Tensor) -> dict:
    scale = w.abs().amax(dim=-1, keepdim=True).clamp(min=1e-12) / 127.0
    return {"int8": torch.round(w / scale).to(torch.int8), "scale": scale.float()}


def _pack(name: str, value: torch.Tensor, acting: bool):
    """One state-dict entry in a resume file (see ``compact_checkpoint``)."""
    if not value.is_floating_point() or _is_normaliser(name):
        return value
    return value.half() if acting or value.dim() < 2 else _int8(value)


def compact_checkpoint(saved: dict) -> dict:
    """The resume file of a full checkpoint: the acting network in fp16, the other networks'
    matrices in int8 (per-row scales; vectors fp16), observation normalisers and integer buffers
    unchanged, optimiser states and rebuildable networks (``REBUILT``, ``DROPPED``) left out (a
    resumed run restarts Adam at the saved learning rate), the rest (iteration, counters,
    learning rate, config) as is. Under 5 MiB for every cell config with AMP, either algorithm."""
    out = {"format": RESUME_FORMAT}
    for key, value in saved.items():
        if key.endswith("optimizer_state_dict") or key in REBUILT or key in DROPPED:
            continue
        if key.endswith("_state_dict"):
            value = {k: _pack(k, v, key in ACTING_NETWORKS) for k, v in value.items()}
        out[key] = value
    return out


def expand_checkpoint(compact: dict) -> dict:
    """The inverse of ``compact_checkpoint`` up to rounding: fp32 weights, rebuilt networks."""
    def unpack(v):
        if isinstance(v, dict):
            return v["int8"].float() * v["scale"]
        return v.float() if v.dtype == torch.float16 else v
    out = {key: ({k: unpack(v) for k, v in value.items()} if key.endswith("_state_dict") else value)
           for key, value in compact.items() if key != "format"}
    for key, source in REBUILT.items():
        if source in out and "log_alpha" in out:  # an off-policy checkpoint: its critics have targets
            out[key] = {k: v.clone() for k, v in out[source].items()}
    return out


# ---------------------------------------------------------------------------- the runner


class PacmanRunner(OnPolicyRunner):
    """rsl-rl's runner for any learner, with its own loop: a console line per iteration,
    progress lines in long phases, learning curves, a wall-clock budget, stop requests, atomic
    checkpoints with ``latest.pt``, ``resume.pt`` and exports, step and time counters that survive
    a resume, and gloo on the CPU."""

    progress_every_s = 10.0
    """Seconds between progress lines while one phase of an iteration lasts (long CPU
    iterations; a GPU iteration is over long before the first)."""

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
        with _quiet_stdout(verbose):  # rsl-rl prints its model summaries
            super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        # the git state of this project (not of the installed rsl-rl) goes with each run
        self.logger.git_status_repos = [str(PROJECT_ROOT)] if (PROJECT_ROOT / ".git").exists() else []
        self.current_learning_iteration = -1  # the index of the last completed iteration

    @property
    def iterations_done(self) -> int:
        return self.current_learning_iteration + 1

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

    # ------------------------------------------------------------------ the loop

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """Run ``num_learning_iterations`` iterations (fewer if the budget or a stop request ends
        them), saving every ``save_interval`` and at the end."""
        if init_at_random_ep_len:
            self.env.episode_length_buf = torch.randint_like(self.env.episode_length_buf,
                                                             high=int(self.env.max_episode_length))
        self.target = self.iterations_done + num_learning_iterations
        obs = self.env.get_observations().to(self.device)
        self.alg.train_mode()
        if self.is_distributed:
            self.alg.broadcast_parameters()
        with _quiet_stdout(self.verbose):
            self.logger.init_logging_writer()
        steps = self.cfg["num_steps_per_env"]
        try:
            with _Progress(self.progress_every_s) as progress:
                for it in range(self.iterations_done, self.target):
                    start = time.time()
                    with torch.inference_mode():
                        nonfinite: dict[str, torch.Tensor] = {}
                        for k in range(steps):
                            progress.set(f"iteration {it + 1}/{self.target}: collecting, step {k + 1}/{steps}")
                            actions = self.alg.act(obs)
                            obs, rewards, dones, extras = self.env.step(actions.to(self.env.device))
                            for source, flag in find_nonfinite(obs, rewards, dones, extras).items():
                                nonfinite[source] = nonfinite[source] | flag if source in nonfinite else flag
                            obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                            self.logger.process_env_step(dones, extras, self.alg.process_env_step(obs, rewards, dones,
                                                                                                  extras))
                        raise_if_nonfinite(nonfinite)
                        collect_time = time.time() - start
                        start = time.time()
                        self.alg.compute_returns(obs)
                    progress.set(f"iteration {it + 1}/{self.target}: learning")
                    loss_dict, stats_dict = self.alg.update()
                    progress.set(None)
                    learn_time = time.time() - start
                    self.current_learning_iteration = it
                    self._log(collect_time, learn_time, loss_dict, stats_dict)
                    if self.logger.writer is not None and self.iterations_done % self.cfg["save_interval"] == 0:
                        self.checkpoint()
                    self._check_stop()
            if self.logger.writer is not None:
                self.checkpoint()
        except _BudgetSpent as stop:
            if self.logger.writer is not None:
                self.checkpoint()
            if not stop.args:
                print(f"train.max_minutes={self.pacman_cfg.train.max_minutes:g} reached after iteration "
                      f"{self.iterations_done}", flush=True)
        finally:
            if getattr(self.alg, "release_cuda_graphs", None) is not None and self.is_distributed:
                self.alg.release_cuda_graphs()

    def _check_stop(self) -> None:
        if self.stop_request is not None and self.stop_request.signal is not None:
            raise _BudgetSpent("interrupted")
        if self.deadline is not None:
            spent = torch.tensor([float(time.monotonic() >= self.deadline)], device=self.device)
            if self.is_distributed:  # every rank stops at the same iteration
                torch.distributed.all_reduce(spent, op=torch.distributed.ReduceOp.MAX)
            if spent.item():
                raise _BudgetSpent

    def _log(self, collect_time: float, learn_time: float, loss_dict: dict, stats_dict: dict) -> None:
        """tensorboard (rsl-rl's logger; its console block only with ``--verbose``), our console
        line and the ``curve.csv`` row of the iteration just completed."""
        logger = self.logger
        curve = learning_curve_values(logger.ep_extras)
        if logger.ep_extras:
            logger.ep_extras[0].update(curve)
        it = self.current_learning_iteration
        with _quiet_stdout(self.verbose):
            logger.log(it=it, start_it=0, total_it=self.target, collect_time=collect_time, learn_time=learn_time,
                       loss_dict=loss_dict, stats_dict=stats_dict)
        if logger.writer is None:
            return
        rewards = logger.step_buffers.get("Training/mean_reward")
        row = {"iteration": self.iterations_done, "env_steps": logger.tot_timesteps,
               "train_seconds": round(logger.tot_time, 3), "wall_seconds": round(self.wall_seconds, 3),
               "throws_resolved": curve.get("dodge/throws_resolved", 0),
               **{k.split("/")[1]: curve.get(k, math.nan) for k in CURVE_RATES},
               "mean_reward": statistics.mean(rewards) if rewards else math.nan,
               "mean_episode_length": statistics.mean(logger.length_buffer) if logger.length_buffer else math.nan,
               "style_share": stats_dict.get("amp/style_share", math.nan),
               "collect_seconds": round(collect_time, 4), "learn_seconds": round(learn_time, 4)}
        path = Path(logger.log_dir) / "curve.csv"
        new = not path.is_file()
        with open(path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
            if new:
                writer.writeheader()
            writer.writerow(row)
        print(self._console_line(row, collect_time + learn_time), flush=True)

    def _console_line(self, row: dict, iteration_s: float) -> str:
        """One line: iteration n/total, env steps/s, collection and learning seconds, mean return,
        the dodge rates over the throws the iteration resolved, the style share, and the ETA to
        ``max_minutes`` or ``max_iterations``, whichever comes first."""
        n, steps = row["iteration"], self.cfg["num_steps_per_env"] * self.env.num_envs * self.gpu_world_size
        left_it = (self.target - n) * iteration_s
        eta, until = left_it, "max_iterations"
        if self.deadline is not None and self.deadline - time.monotonic() < left_it:
            eta, until = self.deadline - time.monotonic(), "max_minutes"
        parts = [f"iteration {n}/{self.target}", f"{steps / max(iteration_s, 1e-9):,.0f} steps/s",
                 f"collect {row['collect_seconds']:.2f} s", f"learn {row['learn_seconds']:.2f} s",
                 "return –" if math.isnan(row["mean_reward"]) else f"return {row['mean_reward']:.2f}"]
        throws = int(row["throws_resolved"])
        if throws:
            parts.append(f"success {_pct(row['success_rate'])} hit {_pct(row['throw_hit_rate'])} "
                         f"fall {_pct(row['throw_fall_rate'])} of {throws} throws")
        if not math.isnan(row["style_share"]):
            parts.append(f"style {row['style_share']:.2f}")
        parts.append(f"ETA {_duration(eta)} ({until})")
        return "  ".join(parts)

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> Path:
        """``model_<n>.pt`` (the full checkpoint after n iterations), ``latest.pt`` (its copy),
        ``resume.pt`` (the compact resume file) and the exports, each written to a temporary name
        and renamed. A stop request's second signal waits until they are written."""
        path = Path(self.logger.log_dir) / f"model_{self.iterations_done}.pt"
        stop = self.stop_request
        if stop is not None:
            stop.saving = True
        try:
            self.save(str(path))
        finally:
            if stop is not None:
                stop.saving = False
        return path

    def save(self, path: str, infos: dict | None = None) -> None:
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
        meta = policy_metadata(self.pacman_cfg, self.env.layout, self.env.num_actor_obs, self.iterations_done)
        actor = self.alg.get_policy()
        export_policy(actor, path.parent / "export" / path.stem, meta)
        export_policy(actor, path.parent / "export", meta)  # the latest checkpoint's export, kept current

    def _check_fits(self, path, loaded: dict) -> None:
        """One line when a checkpoint cannot continue this run: trained for another cell, task or
        learner, or with weights of other shapes (naming the group, the tensor and both shapes)."""
        cfg, saved_cfg = self.pacman_cfg, loaded.get("pacman_config", {})
        env_saved, train_saved = saved_cfg.get("env", {}), saved_cfg.get("train", {})
        here = {"task": cfg.env.task, "perception": cfg.env.perception, "barrier": cfg.env.barrier,
                "learner": cfg.train.learner}
        there = {"task": env_saved.get("task", "dodge"), "perception": env_saved.get("perception"),
                 "barrier": env_saved.get("barrier"),
                 "learner": ("dagger" if (train_saved.get("distill", {}) or {}).get("teacher")
                             or train_saved.get("teacher") else train_saved.get("algorithm", "ppo"))}
        for key in here:
            if there[key] is not None and there[key] != here[key]:
                raise ValueError(f"checkpoint {path} was trained with {key} {there[key]!r}, this config has "
                                 f"{here[key]!r}: resume it with the config it was trained with")
        saved = self.alg.save()
        for group, state in saved.items():
            if not group.endswith("_state_dict") or group.endswith("optimizer_state_dict") or group not in loaded:
                continue
            for name, mine in state.items():
                theirs = loaded[group].get(name)
                if torch.is_tensor(mine) and torch.is_tensor(theirs) and theirs.shape != mine.shape:
                    raise ValueError(f"checkpoint {path} does not fit this config: {group.removesuffix('_state_dict')} "
                                     f"{name} has shape {tuple(theirs.shape)} in the checkpoint, "
                                     f"{tuple(mine.shape)} here")

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None):
        """A full checkpoint or a compact ``resume.pt`` (then without optimiser state: the
        optimisers start afresh at the saved learning rate)."""
        try:
            with warnings.catch_warnings():  # an export given here is reported below, in one line
                warnings.filterwarnings("ignore", message=".*looks like a TorchScript archive")
                loaded = torch.load(path, weights_only=False, map_location=map_location)
        except Exception as err:  # noqa: BLE001 - truncated, not a torch file, ...
            raise ValueError(f"cannot read checkpoint {path}: {type(err).__name__}: "
                             f"{str(err).strip().splitlines()[0] if str(err).strip() else ''}") from None
        if not isinstance(loaded, dict) or "iter" not in loaded:
            raise ValueError(f"{path} is not a training checkpoint (an exported policy?): resume from a run "
                             "directory's latest.pt, model_<n>.pt or resume.pt")
        fmt = loaded.get("format")
        if fmt is not None and fmt != RESUME_FORMAT and fmt not in OLD_RESUME_FORMATS:
            raise ValueError(f"{path}: unknown resume format {fmt!r} (this version reads {RESUME_FORMAT})")
        if fmt is not None:
            loaded = expand_checkpoint(loaded)
            if load_cfg is None:
                load_cfg = {k.removesuffix("_state_dict"): True for k in loaded if k.endswith("_state_dict")}
                load_cfg.update(iteration=True, optimizer=False)
        self._check_fits(path, loaded)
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


# ---------------------------------------------------------------------------- pacman-train


def _check_teacher(cfg: Config) -> None:
    """One-line errors for a teacher that cannot teach this student (``train.distill.teacher``)."""
    from pacman_rl.rl.distill import teacher_metadata

    teacher = cfg.train.distill.teacher
    meta = teacher_metadata(teacher)
    if meta.get("perception") != "state":
        raise ConfigError(f"train.distill.teacher {teacher}: a teacher must be a state-oracle policy, "
                          f"this one has perception {meta.get('perception')!r}")
    if meta.get("barrier") != cfg.env.barrier:
        raise ConfigError(f"train.distill.teacher {teacher}: trained with barrier {meta.get('barrier')!r}, "
                          f"the student's cell has {cfg.env.barrier!r} (distil within one barrier mode)")
    if cfg.env.task != "dodge":
        raise ConfigError("train.distill.teacher: only dodge cells are distilled")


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
    save); a second abandons the iteration at once (the last checkpoint stays as it is), except
    while a checkpoint is being written, which finishes first."""

    def __init__(self):
        self.signal: int | None = None
        self.saving = False
        self._previous = {}

    def __enter__(self):
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, sig, frame) -> None:
        if self.signal is not None:
            if self.saving:
                print("writing the checkpoint first, then stopping", flush=True)
                return
            raise KeyboardInterrupt
        self.signal = sig
        print("stopping after this iteration (again to abandon it)", flush=True)

    def __exit__(self, *exc) -> None:
        import signal

        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _replay_note(cfg: Config, env) -> str | None:
    """The SAC replay's size and memory, as allocated at the first step."""
    if cfg.train.learner != "sac":
        return None
    obs = env.get_observations()
    floats = 2 * sum(obs[g].shape[-1] for g in CRITIC_GROUPS) + env.num_actions + 1  # s and s', a, r
    if env.amp:
        floats += 1 + 2 * env.amp_obs_dim  # task part, (s, s') features
    capacity = replay_capacity(cfg, env.num_envs)
    gb = capacity * (4 * floats + 2) / 1e9  # + done and terminated flags
    return (f"SAC replay: {cfg.train.sac.replay_per_world} transitions per world, {capacity:,} in all, "
            f"{gb:.2f} GB on {env.device}")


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
    if cfg.train.distill.teacher:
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
    if device_name == "cuda":  # TF32 tensor cores for the learners' float32 matrix products
        torch.set_float32_matmul_precision("high")
    hardware = torch.cuda.get_device_name() if device_name == "cuda" else "CPU"
    print(f"pacman-train {config}: {cfg.train.learner.upper()} on {device_name} ({hardware}, "
          f"{torch.get_num_threads()} torch threads), {cfg.env.num_envs} worlds, run directory {out}", flush=True)
    if note:
        print(note, flush=True)
    with _quiet_stdout(verbose):  # warp and rsl-rl print start-up notes
        env = (WalkEnv if cfg.env.task == "walk" else DodgeEnv)(cfg, **env_options(cfg))
    device = str(env.device)
    if device == "cuda:0" and torch.cuda.current_device() != 0:
        device = f"cuda:{torch.cuda.current_device()}"
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=str(out) if rank == 0 else None,
                          device=device, cfg=cfg, started=started, verbose=verbose)
    replay = _replay_note(cfg, env)
    if replay:
        print(replay, flush=True)
    if resume is not None:
        runner.load(resume, map_location=device)
        print(f"resumed {resume}: {runner.iterations_done} iterations done, "
              f"{runner.logger.tot_timesteps:,} env steps so far", flush=True)
    remaining = cfg.train.max_iterations - runner.iterations_done
    if remaining <= 0:
        raise ConfigError(f"nothing to train: the checkpoint has {runner.iterations_done} iterations done and "
                          f"train.max_iterations is {cfg.train.max_iterations} (raise it to go on)")
    if rank == 0:  # only now: a run that cannot start leaves no directory behind
        out.mkdir(parents=True, exist_ok=True)
    with _StopRequest() as stop:
        runner.stop_request = stop
        try:
            runner.learn(num_learning_iterations=remaining, init_at_random_ep_len=cfg.train.random_episode_start)
        except KeyboardInterrupt:
            latest = out / "latest.pt"
            saved = (f"latest.pt holds iteration {torch.load(latest, weights_only=False)['iter'] + 1}; resume with: "
                     f"pacman-train --config {config} --run-dir {out} --resume {latest}" if latest.is_file()
                     else "no checkpoint was written yet")
            print(f"abandoned iteration {runner.iterations_done + 1} (not saved); {saved}", flush=True)
            raise SystemExit(130) from None
    if device.startswith("cuda"):
        print(f"peak GPU memory of the torch allocator: {torch.cuda.max_memory_allocated() / 2**30:.1f} GiB "
              "(warp's own buffers not counted)", flush=True)
    if stop.signal is not None:
        print(f"stopped after iteration {runner.iterations_done}; resume with: pacman-train "
              f"--config {config} --run-dir {out} --resume {out / 'latest.pt'}", flush=True)
    return out
