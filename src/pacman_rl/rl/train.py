"""``pacman-train``: PPO (+ AMP) on DodgeEnv through rsl-rl-lib's ``OnPolicyRunner``.

Owns turning a ``Config`` into rsl-rl's runner configuration, the run directory, atomic
checkpoints (temp file + rename) with a ``latest.pt``, a policy export at every checkpoint, resume,
and the multi-process set-up (``torchrun``: one process per GPU over NCCL, or gloo on the CPU; each
process owns its own worlds and seed, rank 0 alone writes). The environment, the algorithm and the
exporter live in their own modules.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner

from pacman_rl import PROJECT_ROOT
from pacman_rl.config import Config, ConfigError, config_to_dict, load_config
from pacman_rl.deploy.export import export_policy, policy_metadata


def rsl_rl_config(cfg: Config, amp_obs_dim: int | None, control_dt: float) -> dict:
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
            "obs_dim": amp_obs_dim, "motion_dir": t.motion_dir or None, "style_weight": cfg.env.rewards.amp_style,
            "reward_dt": control_dt, "hidden_dims": list(t.amp_hidden_dims), "learning_rate": t.amp_learning_rate,
            "grad_penalty": t.amp_grad_penalty, "replay_size": t.amp_replay_size, "batch_size": t.amp_batch_size,
            "num_batches": t.amp_num_batches,
        }
    model = lambda dims: {"class_name": "MLPModel", "hidden_dims": list(dims), "activation": t.activation,  # noqa: E731
                          "obs_normalization": True}
    actor = dict(model(t.actor_hidden_dims), distribution_cfg={"class_name": "GaussianDistribution",
                                                                 "init_std": t.init_noise_std})
    return {
        "num_steps_per_env": t.num_steps_per_env,
        "save_interval": t.save_interval,
        "obs_groups": {"actor": ["actor"], "critic": ["critic"]},  # asymmetric actor-critic
        "algorithm": algorithm,
        "actor": actor,
        "critic": model(t.critic_hidden_dims),
        "logger": "tensorboard",
        "check_for_nan": True,
    }


class _BudgetSpent(Exception):
    """Raised after an iteration's logging once ``train.max_minutes`` has passed."""


class PacmanRunner(OnPolicyRunner):
    """``OnPolicyRunner`` with atomic checkpoints, ``latest.pt``, exports, a wall-clock budget, and
    gloo on the CPU."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None, device: str, cfg: Config,
                 started: float | None = None):
        """``started``: ``time.monotonic()`` at which ``train.max_minutes`` began (default: now)."""
        self.pacman_cfg = cfg
        budget_s = 60.0 * cfg.train.max_minutes
        self.deadline = (time.monotonic() if started is None else started) + budget_s if budget_s > 0 else None
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)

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

    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        if self.deadline is None:
            return super().learn(num_learning_iterations, init_at_random_ep_len)
        log = self.logger.log

        def log_then_check(**kwargs):
            log(**kwargs)
            spent = torch.tensor([float(time.monotonic() >= self.deadline)], device=self.device)
            if self.is_distributed:  # every rank stops at the same iteration
                torch.distributed.all_reduce(spent, op=torch.distributed.ReduceOp.MAX)
            if spent.item():
                raise _BudgetSpent

        self.logger.log = log_then_check
        try:
            super().learn(num_learning_iterations, init_at_random_ep_len)
        except _BudgetSpent:
            if self.logger.writer is not None:
                self.save(os.path.join(self.logger.log_dir, f"model_{self.current_learning_iteration}.pt"))
                self.logger.stop_logging_writer()
            print(f"train.max_minutes={self.pacman_cfg.train.max_minutes:g} reached after iteration "
                  f"{self.current_learning_iteration}", flush=True)
        finally:
            self.logger.log = log

    def save(self, path: str, infos: dict | None = None) -> None:
        saved = self.alg.save()
        saved["iter"] = self.current_learning_iteration
        saved["infos"] = infos
        saved["pacman_config"] = config_to_dict(self.pacman_cfg)
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(saved, tmp)
        os.replace(tmp, path)
        latest_tmp = path.with_name("latest.pt.tmp")
        shutil.copyfile(path, latest_tmp)
        os.replace(latest_tmp, path.with_name("latest.pt"))
        meta = policy_metadata(self.pacman_cfg, self.env.layout, self.env.num_actor_obs, self.current_learning_iteration)
        actor = self.alg.get_policy()
        export_policy(actor, path.parent / "export" / path.stem, meta)
        export_policy(actor, path.parent / "export", meta)  # the latest checkpoint's export, kept current


def _device_for_rank(cfg: Config) -> Config:
    """Per-process device and seed under torchrun (rank r → cuda:r, seed + r)."""
    rank = int(os.getenv("RANK", "0"))
    local = int(os.getenv("LOCAL_RANK", "0"))
    device = cfg.device
    if int(os.getenv("WORLD_SIZE", "1")) > 1 and device in ("auto", "cuda") and torch.cuda.is_available():
        torch.cuda.set_device(local)
    return dataclasses.replace(cfg, seed=cfg.seed + rank, device=device)


def train(config: str, overrides: list[str], run_dir: str | None = None, resume: str | None = None) -> Path:
    """Train and return the run directory."""
    started = time.monotonic()  # train.max_minutes covers building the env and compiling kernels too
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.envs.walk import WalkEnv

    cfg = load_config(config, overrides)
    if cfg.env.barrier == "joint_cbf_filter":
        raise ConfigError("env.barrier=joint_cbf_filter is evaluation-only: train with joint_cbf and "
                          "evaluate with the filter")
    if resume is not None and not Path(resume).is_file():
        raise FileNotFoundError(f"checkpoint not found: {resume}")
    cfg = _device_for_rank(cfg)
    rank = int(os.getenv("RANK", "0"))
    env = (WalkEnv if cfg.env.task == "walk" else DodgeEnv)(cfg, amp_features=cfg.train.amp)
    device = str(env.device)
    if device == "cuda:0" and torch.cuda.current_device() != 0:
        device = f"cuda:{torch.cuda.current_device()}"
    stem = Path(config).stem
    out = Path(run_dir) if run_dir else PROJECT_ROOT / "runs" / stem / time.strftime("%Y%m%d-%H%M%S")
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    amp_dim = env.amp_obs_dim if cfg.train.amp else None
    runner = PacmanRunner(env, rsl_rl_config(cfg, amp_dim, env.dt), log_dir=str(out) if rank == 0 else None,
                          device=device, cfg=cfg)
    if resume is not None:
        runner.load(resume, map_location=device)
        runner.current_learning_iteration += 1  # the saved iteration is complete
    remaining = cfg.train.max_iterations - runner.current_learning_iteration
    if remaining > 0:
        runner.learn(num_learning_iterations=remaining)
    return out
