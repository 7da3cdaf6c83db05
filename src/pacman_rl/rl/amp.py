"""AMP (adversarial motion prior) as one component, and the two learners that carry it.

``AMP`` owns the discriminator over (s, s′) body-feature pairs, its LSGAN loss with a gradient
penalty on expert samples, the expert clips, the style reward, the release's mix of the style
reward into the task reward (0.5 · r_task + 0.5 · (0.5 · style), the style term not × dt), the
logged style share, and their optimiser and checkpoint state. It owns no rollout: a learner hands
it pairs and asks it for rewards.

- ``AMPPPO`` (rsl-rl's PPO, as ``rl/ppo.py`` runs it) mixes the style reward in as each step is
  stored and keeps the policy pairs in ``PairBuffer`` for the discriminator.
- ``AMPSAC`` (rsl-rl's SAC) stores every transition's pair and task reward beside its replay
  (``StyleReplay``): every sampled window gets its style reward from the *current*
  discriminator, and the discriminator trains on replayed pairs.

Both are reached through ``algorithm.class_name`` ("pacman_rl.rl.amp:AMPPPO" / ":AMPSAC") with the
``amp_cfg`` dict among the algorithm's arguments, so rsl-rl needs no fork.

Data contract with the environment: the observation group ``amp`` holds the features of the state
the policy acts in (s); ``extras["amp_next"]`` holds the features of the state the step reached
(s′), taken *before* auto-reset, so a reset never pairs an episode's last state with the next
episode's first.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn as nn
from rsl_rl.algorithms import SAC
from rsl_rl.modules import MLP, EmpiricalNormalization
from rsl_rl.storage import ReplayBuffer
from tensordict import TensorDict

from pacman_rl.rl.ppo import PacmanPPO


class AMPDiscriminator(nn.Module):
    """D(s, s′): an MLP on normalised feature pairs, trained with LSGAN targets +1 (expert), −1 (policy)."""

    def __init__(self, pair_dim: int, hidden_dims=(1024, 512, 256), grad_penalty: float = 10.0):
        super().__init__()
        self.normalizer = EmpiricalNormalization(pair_dim)
        self.mlp = MLP(pair_dim, 1, list(hidden_dims), "relu")
        self.grad_penalty = grad_penalty

    def parameter_groups(self, weight_decay: tuple[float, float]) -> list[dict]:
        """Optimiser groups: the trunk with ``weight_decay[0]``, the output layer with ``weight_decay[1]``."""
        head = self.mlp[-1]
        head_ids = {id(p) for p in head.parameters()}
        trunk = [p for p in self.mlp.parameters() if id(p) not in head_ids]
        return [{"params": trunk, "weight_decay": float(weight_decay[0])},
                {"params": list(head.parameters()), "weight_decay": float(weight_decay[1])}]

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        """(..., 2F) → (...) raw scores."""
        return self.mlp(self.normalizer(pairs)).squeeze(-1)

    @torch.no_grad()
    def style_reward(self, pairs: torch.Tensor) -> torch.Tensor:
        """max(0, 1 − ¼ (D − 1)²) per pair (...), in [0, 1]."""
        return (1.0 - 0.25 * (self(pairs) - 1.0).square()).clamp(min=0.0)

    def loss(self, expert: torch.Tensor, policy: torch.Tensor) -> dict[str, torch.Tensor]:
        """LSGAN loss + gradient penalty on expert samples; also the accuracy of the sign test."""
        expert = expert.detach().requires_grad_(True)
        d_expert, d_policy = self(expert), self(policy.detach())
        lsgan = 0.5 * ((d_expert - 1.0).square().mean() + (d_policy + 1.0).square().mean())
        grad = torch.autograd.grad(d_expert.sum(), expert, create_graph=True)[0]
        penalty = grad.square().sum(-1).mean()
        accuracy = 0.5 * ((d_expert > 0).float().mean() + (d_policy < 0).float().mean())
        return {"loss": lsgan + self.grad_penalty * penalty, "lsgan": lsgan, "grad_penalty": penalty,
                "accuracy": accuracy, "d_expert": d_expert.mean(), "d_policy": d_policy.mean()}


class PairBuffer:
    """Ring buffer of the latest ``capacity`` policy (s, s′) pairs, on the training device."""

    def __init__(self, capacity: int, pair_dim: int, device):
        self.data = torch.zeros(capacity, pair_dim, device=device)
        self.capacity = capacity
        self.head = 0
        self.size = 0

    def insert(self, pairs: torch.Tensor) -> None:
        n = pairs.shape[0]
        if n >= self.capacity:
            self.data.copy_(pairs[-self.capacity :])
            self.head, self.size = 0, self.capacity
            return
        idx = (torch.arange(n, device=self.data.device) + self.head) % self.capacity
        self.data[idx] = pairs
        self.head = (self.head + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        idx = torch.randint(0, max(self.size, 1), (n,), device=self.data.device, generator=generator)
        return self.data[idx]


class AMP:
    """The motion prior of one learner (see the module docstring).

    ``cfg`` (the ``amp_cfg`` algorithm argument): ``obs_dim`` (F, one state's features),
    ``motion_dir`` (clip folder, or None for the project's ``motions/``), ``task_share`` (0.5) and
    ``style_weight`` (0.5): the reward a learner stores is task_share · r_task + (1 − task_share) ·
    style_weight · style, per step; ``hidden_dims``, ``weight_decay`` (trunk, head),
    ``learning_rate``, ``grad_penalty`` (10), ``max_grad_norm``, ``replay_size`` (PPO's pair
    buffer), ``pairs_per_iteration`` (policy and expert pairs the discriminator sees per update)
    and ``num_batches`` (discriminator steps they are split into).
    """

    def __init__(self, cfg: dict, device, world_size: int = 1):
        from pacman_rl.motions.features import load_motion_library  # the expert data

        self.device = device
        self.world_size = world_size
        self.obs_dim = int(cfg["obs_dim"])
        self.pair_dim = 2 * self.obs_dim
        self.task_share = float(cfg.get("task_share", 0.5))
        self.style_weight = float(cfg.get("style_weight", 0.5))
        self.num_batches = int(cfg.get("num_batches", 4))
        self.batch_size = max(1, int(cfg.get("pairs_per_iteration", 49152)) // self.num_batches)
        self.max_grad_norm = float(cfg.get("max_grad_norm", 1.0))
        self.discriminator = AMPDiscriminator(self.pair_dim, cfg.get("hidden_dims", (1024, 512, 256)),
                                              float(cfg.get("grad_penalty", 10.0))).to(device)
        self.optimizer = torch.optim.Adam(self.discriminator.parameter_groups(cfg.get("weight_decay", (1e-3, 1e-2))),
                                          lr=float(cfg.get("learning_rate", 1e-4)))
        self.replay_size = int(cfg.get("replay_size", 200_000))
        self.motions = load_motion_library(cfg.get("motion_dir"), device)
        if self.motions.feature_dim != self.obs_dim:
            raise ValueError(f"AMP features: the environment gives {self.obs_dim} per state, "
                             f"the motion library {self.motions.feature_dim}")
        self._sums = torch.zeros(3, device=device)
        """Sums since the last ``stats()`` of the stored reward's style part, its task part, and the steps."""

    # ------------------------------------------------------------------ rewards

    @staticmethod
    def pairs(s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """(..., 2F) discriminator inputs of states ``s`` and successors ``s_next`` (..., F)."""
        return torch.cat([s, s_next], dim=-1)

    def style_part(self, pairs: torch.Tensor) -> torch.Tensor:
        """(...) the style part of the stored reward for pairs (..., 2F): (1 − share) · w · style,
        the style from the current discriminator."""
        return (1.0 - self.task_share) * self.style_weight * self.discriminator.style_reward(pairs)

    def mix(self, task: torch.Tensor, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(task part, style part) of the stored reward for task rewards (...) and pairs (..., 2F)."""
        return self.task_share * task, self.style_part(pairs)

    def record(self, task_part: torch.Tensor, style_part: torch.Tensor) -> None:
        """Add one collected step to the logged style share."""
        self._sums += torch.stack([style_part.mean(), task_part.mean(), torch.ones((), device=self.device)])

    def stats(self) -> dict[str, float]:
        """The style and task parts of the stored reward per step, and the style's share of their
        sum, since the last call (``amp/…`` in the console, tensorboard and ``curve.csv``)."""
        style, task, _ = (self._sums / self._sums[2].clamp(min=1)).tolist()
        self._sums.zero_()
        share = style / (style + abs(task)) if style + abs(task) > 0 else 0.0
        return {"amp/style_reward": style, "amp/task_reward": task, "amp/style_share": share}

    # ------------------------------------------------------------------ discriminator

    def update(self, policy_pairs: Callable[[int], torch.Tensor]) -> dict[str, float]:
        """``num_batches`` discriminator steps on clip pairs against ``policy_pairs(n)``; the mean losses."""
        sums: dict[str, torch.Tensor] = {}
        disc = self.discriminator
        for _ in range(self.num_batches):
            expert = self.motions.sample(self.batch_size)
            policy = policy_pairs(self.batch_size)
            out = disc.loss(expert, policy)
            self.optimizer.zero_grad()
            out["loss"].backward()
            if self.world_size > 1:
                for p in disc.parameters():
                    if p.grad is not None:
                        torch.distributed.all_reduce(p.grad)
                        p.grad /= self.world_size
            nn.utils.clip_grad_norm_(disc.parameters(), self.max_grad_norm)
            self.optimizer.step()
            disc.normalizer.update(torch.cat([expert, policy], dim=0))
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + v.detach()
        keys = list(sums)
        means = (torch.stack([sums[k] for k in keys]) / self.num_batches).tolist()  # one sync
        return {f"amp_{k}": v for k, v in zip(keys, means)}

    def state_dict(self) -> dict:
        return {"amp_discriminator_state_dict": self.discriminator.state_dict(),
                "amp_optimizer_state_dict": self.optimizer.state_dict()}

    def load(self, loaded: dict, load_cfg: dict | None, strict: bool) -> None:
        if load_cfg is None or load_cfg.get("amp_discriminator", load_cfg.get("amp", True)):
            self.discriminator.load_state_dict(loaded["amp_discriminator_state_dict"], strict=strict)
            if (load_cfg is None or load_cfg.get("optimizer")) and "amp_optimizer_state_dict" in loaded:
                self.optimizer.load_state_dict(loaded["amp_optimizer_state_dict"])

    def broadcast(self) -> None:
        for tensor in self.discriminator.state_dict().values():
            torch.distributed.broadcast(tensor, src=0)


class _CarriesAMP:
    """What a learner with an ``AMP`` component forwards to it: the state s of each action, the
    discriminator's train/eval mode, checkpoints and multi-GPU broadcast."""

    amp: AMP

    def act(self, obs: TensorDict) -> torch.Tensor:
        self._amp_state = obs["amp"].clone()
        return super().act(obs)

    def step_pairs(self, extras: dict) -> torch.Tensor:
        """(N, 2F) this step's (s, s′) pairs."""
        return self.amp.pairs(self._amp_state, extras["amp_next"].to(self.device))

    def train_mode(self) -> None:
        super().train_mode()
        self.amp.discriminator.train()

    def eval_mode(self) -> None:
        super().eval_mode()
        self.amp.discriminator.eval()

    def save(self) -> dict:
        return {**super().save(), **self.amp.state_dict()}

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        iteration = super().load(loaded_dict, load_cfg, strict)
        self.amp.load(loaded_dict, load_cfg, strict)
        return iteration

    def broadcast_parameters(self) -> None:
        super().broadcast_parameters()
        self.amp.broadcast()


class AMPPPO(_CarriesAMP, PacmanPPO):
    """PPO whose stored rewards include the style reward, with discriminator steps after each PPO update."""

    def __init__(self, actor, critic, storage, amp_cfg: dict, **kwargs):
        super().__init__(actor, critic, storage, **kwargs)
        self.amp = AMP(amp_cfg, self.device, self.gpu_world_size)
        self.pair_buffer = PairBuffer(self.amp.replay_size, self.amp.pair_dim, self.device)

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> dict:
        pairs = self.step_pairs(extras)
        task, style = self.amp.mix(rewards, pairs)
        self.amp.record(task, style)
        self.pair_buffer.insert(pairs)
        return super().process_env_step(obs, task + style, dones, extras)

    def update(self) -> tuple[dict[str, float], dict[str, float]]:
        losses, stats = super().update()
        losses.update(self.amp.update(self.pair_buffer.sample))
        stats.update(self.amp.stats())
        return losses, stats


class StyleReplay(ReplayBuffer):
    """SAC's replay with each transition's task-reward part and AMP pair kept beside it
    (``window``: (slots, N, 1 + 2F), written at the replay's write cursor). ``sample`` returns
    the windows' per-step rewards as task part + the style part of the current discriminator,
    so a sampled n-step return always reflects the discriminator of the moment."""

    def __init__(self, base: ReplayBuffer, amp: AMP):
        if base.max_memory_fraction is not None:
            raise ValueError("StyleReplay sizes its window data with the replay: use no memory fraction")
        super().__init__(base.num_envs, base.num_slots * base.num_envs, base.min_steps_per_env, None, base.device)
        self.amp = amp
        self.window = torch.zeros(self.num_slots, self.num_envs, 1 + amp.pair_dim, device=base.device)

    def write_amp(self, task_part: torch.Tensor, pairs: torch.Tensor) -> None:
        """Record the next transition's (N,) task part and (N, 2F) pairs (call before it is written)."""
        self.window.index_copy_(0, self.write_index.view(1), torch.cat([task_part.unsqueeze(-1), pairs], -1)[None])

    def sample(self, batch_size: int, length: int = 1) -> ReplayBuffer.Batch:
        rewards, self.rewards = self.rewards, self.window  # the windows gather (task part, s, s′) per step
        try:
            batch = super().sample(batch_size, length)
        finally:
            self.rewards = rewards
        data = batch.rewards  # (B, L, 1 + 2F)
        batch.rewards = data[..., 0] + self.amp.style_part(data[..., 1:])
        return batch

    def sample_pairs(self, n: int) -> torch.Tensor:
        """(n, 2F) pairs of random stored transitions (the discriminator's policy samples)."""
        slot = torch.randint(0, max(self.num_steps, 1), (n,), device=self.device)
        slot = (self.step - 1 - slot) % self.num_slots
        env = torch.randint(0, self.num_envs, (n,), device=self.device)
        return self.window[slot, env, 1:]


class AMPSAC(_CarriesAMP, SAC):
    """SAC on the release's mixed reward, the style part recomputed for every sampled batch, with
    discriminator steps after each iteration's SAC updates."""

    def __init__(self, actor, critics, storage, amp_cfg: dict, **kwargs):
        multi_gpu = kwargs.get("multi_gpu_cfg")
        amp = AMP(amp_cfg, kwargs.get("device", "cpu"), multi_gpu["world_size"] if multi_gpu else 1)
        super().__init__(actor, critics, StyleReplay(storage, amp), **kwargs)
        self.amp = amp

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> dict:
        pairs = self.step_pairs(extras)
        task, style = self.amp.mix(rewards.to(self.device), pairs)
        self.amp.record(task, style)
        self.storage.write_amp(task, pairs)
        return super().process_env_step(obs, task + style, dones, extras)

    def update(self) -> tuple[dict[str, float], dict[str, float]]:
        losses, stats = super().update()
        if self.storage.num_steps > 0:
            losses.update(self.amp.update(self.storage.sample_pairs))
        stats.update(self.amp.stats())
        return losses, stats
