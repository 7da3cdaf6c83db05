"""The reset regime of ``pacman-eval`` (SPEC §10): one seeded throw per world from a clean stand.

Each world settles for ``SETTLE_STEPS`` with the dodge policy acting, then its throw is injected;
the first hit or fall within the trial window latches the outcome. Owns that protocol only; the
throw set and the result files belong to ``benchmark.py``.
"""

from __future__ import annotations

import torch

from pacman_rl.envs.dodge import TRIAL_STEPS
from pacman_rl.envs.launcher import Throws
from pacman_rl.eval.trials import SETTLE_STEPS, PolicyAdapter, Progress, Result, eval_config


def run_reset_regime(policy: PolicyAdapter, throws: Throws, device: str = "auto", num_envs: int | None = None,
                     seed: int = 0, on_step=None, overrides=()) -> Result:
    """One throw per world from a clean stand; ``num_envs`` worlds at a time (default: all throws);
    ``overrides`` (``key=value``) on the benchmark's env config (``trials.eval_config``)."""
    from pacman_rl.envs.dodge import DodgeEnv

    n = len(throws)
    batch = min(num_envs or n, n)
    hits, falls = [], []
    env = None
    steps = SETTLE_STEPS + TRIAL_STEPS + 2
    progress = Progress("reset regime", n * steps)
    for start in range(0, n, batch):
        idx = torch.arange(start, min(start + batch, n))
        if env is None or len(idx) != env.num_envs:
            env = DodgeEnv(eval_config(policy, len(idx), device, seed, overrides), freeze_robot=policy.freeze)
            policy.check_input(env.num_actor_obs)
        part = throws.index(idx.unsqueeze(1))
        env.set_throw_schedule(part, torch.full((len(idx), 1), SETTLE_STEPS * env.dt))
        obs = env.reset_all()["actor"]
        hit = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
        fell = torch.zeros_like(hit)
        launched_at = torch.full((env.num_envs,), -1, device=env.device)
        for step in range(SETTLE_STEPS + TRIAL_STEPS + 2):
            obs_td, _, _, _ = env.step(policy(obs))
            obs = obs_td["actor"]
            open_ = ~hit & ~fell
            launched_at = torch.where(open_ & (launched_at < 0) & env.launcher.launched, step, launched_at)
            # a fall latches from the first step (a robot that collapses while settling has failed);
            # a hit counts within the trial window of the world's throw
            in_window = (launched_at < 0) | (step - launched_at < TRIAL_STEPS)
            hit |= open_ & in_window & (launched_at >= 0) & env.last_hit
            fell |= open_ & in_window & env.last_fall & ~env.last_hit
            if on_step is not None:
                on_step(env, step)
            progress(start * steps + (step + 1) * len(idx),
                     f" world-steps (throws {start + 1}–{start + len(idx)} of {n})")
        hits += hit.cpu().tolist()
        falls += fell.cpu().tolist()
    return Result(policy.spec, "reset", hits, falls, up=throws.up.cpu().tolist(), starts=["reset"] * n)
