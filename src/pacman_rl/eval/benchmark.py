"""``pacman-eval``: the controlled dodge benchmark (SPEC §10) with seeded throws.

Owns the throw set of a sweep (drawn from a seed, saved with the results, identical for every
policy), the reset regime (one throw per world from a clean stand: settle, inject, latch the first
hit or fall within the trial window), the policy adapters (``statue``: the frozen default pose;
``zero``: zero action; any TorchScript ``policy.pt`` with its ``policy.json``), the success rate
with its Wilson interval, and the result files. The environment does the physics.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pacman_rl.config import Config, load_config
from pacman_rl.envs.launcher import Throws, seeded_throws

SETTLE_STEPS = 20
"""Control steps of standing before the throw (≥ 19 so the 18-steps-back depth frame is real)."""
TRIAL_STEPS = 120
"""Control steps from launch in which a hit or fall fails the trial (2.4 s)."""


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion, as fractions."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class Result:
    """Outcomes of one policy on one throw set: per throw hit / fall / success."""

    policy: str
    regime: str
    hits: list[bool]
    falls: list[bool]
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.hits)

    @property
    def successes(self) -> int:
        return sum(not (h or f) for h, f in zip(self.hits, self.falls))

    def summary(self) -> str:
        lo, hi = wilson_interval(self.successes, self.n)
        rate = 100.0 * self.successes / max(self.n, 1)
        return (f"success {self.successes}/{self.n} = {rate:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] "
                f"falls {sum(self.falls)}")


class PolicyAdapter:
    """Maps the env's actor observation to actions: statue, zero, or a TorchScript export."""

    def __init__(self, spec: str, perception: str | None = None, barrier_filter: bool = False):
        self.spec = spec
        self.module = None
        self.meta: dict = {}
        if spec not in ("statue", "zero"):
            from pacman_rl.deploy.export import load_policy

            self.module, self.meta = load_policy(spec)
        self.perception = perception or self.meta.get("perception", "state")
        self.barrier_filter = barrier_filter
        self.freeze = spec == "statue"

    def check_input(self, obs_dim: int) -> None:
        """One-line error when the module's input size is not the observation's."""
        if self.module is None:
            return
        expect = _input_size(self.module)
        if expect is not None and expect != obs_dim:
            raise ValueError(f"policy {self.spec} expects {expect} inputs, the {self.perception} observation "
                             f"has {obs_dim}")
        try:
            with torch.no_grad():
                out = self.module(torch.zeros(1, obs_dim))
        except RuntimeError as err:
            raise ValueError(f"policy {self.spec} does not accept a ({obs_dim},) {self.perception} observation: "
                             f"{str(err).strip().splitlines()[0]}") from None
        if out.shape[-1] != 29:
            raise ValueError(f"policy {self.spec} outputs {out.shape[-1]} actions, the G1 has 29")

    def __call__(self, actor_obs: torch.Tensor) -> torch.Tensor:
        if self.module is None:
            return torch.zeros(actor_obs.shape[0], 29, device=actor_obs.device)
        with torch.no_grad():
            return self.module(actor_obs.cpu()).to(actor_obs.device)


def _input_size(module) -> int | None:
    normalizer = getattr(module, "obs_normalizer", None)
    mean = getattr(normalizer, "_mean", None)
    if isinstance(mean, torch.Tensor):
        return int(mean.shape[-1])
    return None


def eval_config(policy: PolicyAdapter, num_envs: int, device: str, seed: int) -> Config:
    """The benchmark's env config: clean stands (no joint noise, heading 0), no ball-free worlds,
    no camera randomisation, the policy's perception, the filter when asked."""
    return load_config("base.yaml", [
        f"device={device}", f"seed={seed}", f"env.num_envs={num_envs}", f"env.perception={policy.perception}",
        f"env.barrier={'joint_cbf_filter' if policy.barrier_filter else 'none'}",
        "env.reset_joint_noise=0.0", "env.reset_yaw=false", "env.throws.standing_fraction=0.0",
        "env.camera.randomize=false", "env.episode_length_s=30.0",
    ])


def run_reset_regime(policy: PolicyAdapter, throws: Throws, device: str = "auto", num_envs: int | None = None,
                     seed: int = 0, on_step=None) -> Result:
    """One throw per world from a clean stand; ``num_envs`` worlds at a time (default: all throws)."""
    from pacman_rl.envs.dodge import DodgeEnv

    n = len(throws)
    batch = min(num_envs or n, n)
    hits, falls = [], []
    env = None
    for start in range(0, n, batch):
        idx = torch.arange(start, min(start + batch, n))
        if env is None or len(idx) != env.num_envs:
            env = DodgeEnv(eval_config(policy, len(idx), device, seed), freeze_robot=policy.freeze)
            policy.check_input(env.num_actor_obs)
        part = throws.index(idx.unsqueeze(1))
        env.set_throw_schedule(part, torch.full((len(idx), 1), SETTLE_STEPS * env.dt))
        everyone = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
        env._reset(everyone)
        env.sim.forward()
        env.perception.update(everyone, env.launcher.in_flight)
        obs = env._observations(everyone)["actor"]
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
        hits += hit.cpu().tolist()
        falls += fell.cpu().tolist()
    return Result(policy.spec, "reset", hits, falls)


def evaluate(policy_spec: str, throws_n: int = 100, seed: int = 0, regime: str = "reset", device: str = "auto",
             num_envs: int | None = None, out: str | None = None, perception: str | None = None,
             barrier_filter: bool = False) -> Result:
    if regime != "reset":
        raise NotImplementedError("--regime deployment: not built yet (needs the walk policy's go-to controller)")
    policy = PolicyAdapter(policy_spec, perception, barrier_filter)
    throws = seeded_throws(throws_n, seed)
    result = run_reset_regime(policy, throws, device, num_envs, seed)
    if out:
        out_dir = Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "throws.json").write_text(json.dumps({"seed": seed, **throws.as_dict()}))
        payload = {"policy": policy_spec, "regime": regime, "perception": policy.perception,
                   "barrier_filter": barrier_filter, "hits": result.hits, "falls": result.falls,
                   "summary": result.summary()}
        tmp = out_dir / "result.json.tmp"
        tmp.write_text(json.dumps(payload, indent=1))
        tmp.replace(out_dir / "result.json")
    return result
