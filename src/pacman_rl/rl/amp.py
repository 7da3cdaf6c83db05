"""AMP (adversarial motion prior) on top of rsl-rl-lib's PPO, used through the stock ``OnPolicyRunner``.

Owns the discriminator over (s, s′) body-feature pairs, its LSGAN loss with a gradient penalty on
expert samples, the replay buffer of policy transitions, the AMP feature normaliser, the style
reward mixed into the task reward (the release's 0.5 · r_task + 0.5 · (0.5 · style), the style
term not × dt), and their optimiser and checkpoint state. ``AMPPPO`` subclasses
``rsl_rl.algorithms.PPO``: ``algorithm.class_name: "pacman_rl.rl.amp:AMPPPO"`` and the keys of
``amp_cfg`` reach it as constructor arguments, so rsl-rl needs no fork.

Data contract with the environment: the observation group ``amp`` holds the features of the state
the policy acts in (s); ``extras["amp_next"]`` holds the features of the state the step reached
(s′), taken *before* auto-reset, so a reset never pairs an episode's last state with the next
episode's first.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from rsl_rl.algorithms import PPO
from rsl_rl.modules import MLP, EmpiricalNormalization
from tensordict import TensorDict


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
        """(B, 2F) → (B,) raw scores."""
        return self.mlp(self.normalizer(pairs)).squeeze(-1)

    @torch.no_grad()
    def style_reward(self, pairs: torch.Tensor) -> torch.Tensor:
        """max(0, 1 − ¼ (D − 1)²) per pair (B,), in [0, 1]."""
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


class ReplayBuffer:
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


class AMPPPO(PPO):
    """PPO whose rewards include the AMP style reward, with a discriminator update after each PPO update.

    Extra constructor arguments (``algorithm`` config keys):
        amp_cfg: dict with ``obs_dim`` (F, one state's features), ``motion_dir`` (clip folder, or
            None for the project's ``motions/``), ``task_share`` (0.5) and ``style_weight`` (0.5):
            the reward stored for PPO is task_share · r_task + (1 − task_share) · style_weight ·
            style, per step (the style term is not × dt); ``hidden_dims``, ``weight_decay``
            (trunk, head), ``learning_rate``, ``grad_penalty`` (10), ``replay_size``,
            ``pairs_per_iteration`` (policy and expert pairs the discriminator sees per update)
            and ``num_batches`` (discriminator steps they are split into).
    """

    def __init__(self, actor, critic, storage, amp_cfg: dict, **kwargs):
        super().__init__(actor, critic, storage, **kwargs)
        from pacman_rl.motions.features import load_motion_library  # the expert data

        cfg = dict(amp_cfg)
        self.amp_obs_dim = int(cfg["obs_dim"])
        self.task_share = float(cfg.get("task_share", 0.5))
        self.style_weight = float(cfg.get("style_weight", 0.5))
        self.amp_num_batches = int(cfg.get("num_batches", 4))
        self.amp_batch_size = max(1, int(cfg.get("pairs_per_iteration", 49152)) // self.amp_num_batches)
        pair_dim = 2 * self.amp_obs_dim
        self.discriminator = AMPDiscriminator(pair_dim, cfg.get("hidden_dims", (1024, 512, 256)),
                                              float(cfg.get("grad_penalty", 10.0))).to(self.device)
        self.amp_optimizer = torch.optim.Adam(self.discriminator.parameter_groups(cfg.get("weight_decay", (1e-3, 1e-2))),
                                              lr=float(cfg.get("learning_rate", 1e-4)))
        self.replay = ReplayBuffer(int(cfg.get("replay_size", 200_000)), pair_dim, self.device)
        self.motions = load_motion_library(cfg.get("motion_dir"), self.device)
        if self.motions.feature_dim != self.amp_obs_dim:
            raise ValueError(f"AMP features: the environment gives {self.amp_obs_dim} per state, "
                             f"the motion library {self.motions.feature_dim}")
        self._amp_state: torch.Tensor | None = None
        self._sums = torch.zeros(3, device=self.device)
        """Rollout sums of the stored reward's style part, its task part, and the steps."""

    # ------------------------------------------------------------------ rollout

    def act(self, obs: TensorDict) -> torch.Tensor:
        self._amp_state = obs["amp"].clone()
        return super().act(obs)

    def mix_rewards(self, task: torch.Tensor, style: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(task part, style part) of the stored reward: share · r_task and (1 − share) · w · style."""
        return self.task_share * task, (1.0 - self.task_share) * self.style_weight * style

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> None:
        pairs = torch.cat([self._amp_state, extras["amp_next"].to(self.device)], dim=-1)
        task, style = self.mix_rewards(rewards, self.discriminator.style_reward(pairs))
        self._sums += torch.stack([style.mean(), task.mean(), torch.ones((), device=self.device)])
        self.replay.insert(pairs)
        super().process_env_step(obs, task + style, dones, extras)

    # ------------------------------------------------------------------ update

    def update(self) -> dict[str, float]:
        loss_dict = super().update()
        sums: dict[str, float] = {}
        disc = self.discriminator
        for _ in range(self.amp_num_batches):
            expert = self.motions.sample(self.amp_batch_size)
            policy = self.replay.sample(self.amp_batch_size)
            out = disc.loss(expert, policy)
            self.amp_optimizer.zero_grad()
            out["loss"].backward()
            if self.is_multi_gpu:
                for p in disc.parameters():
                    if p.grad is not None:
                        torch.distributed.all_reduce(p.grad)
                        p.grad /= self.gpu_world_size
            nn.utils.clip_grad_norm_(disc.parameters(), self.max_grad_norm)
            self.amp_optimizer.step()
            disc.normalizer.update(torch.cat([expert, policy], dim=0))
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
        for k, v in sums.items():
            loss_dict[f"amp_{k}"] = v / self.amp_num_batches
        style, task, _ = (self._sums / self._sums[2].clamp(min=1)).tolist()
        self._sums.zero_()
        loss_dict["amp_style_reward"] = style  # per step, as stored (× (1 − share) · w)
        loss_dict["amp_task_reward"] = task
        loss_dict["amp_style_share"] = style / (style + abs(task)) if style + abs(task) > 0 else 0.0
        return loss_dict

    def train_mode(self) -> None:
        super().train_mode()
        self.discriminator.train()

    def eval_mode(self) -> None:
        super().eval_mode()
        self.discriminator.eval()

    # ------------------------------------------------------------------ checkpoints

    def save(self) -> dict:
        saved = super().save()
        saved["amp_discriminator_state_dict"] = self.discriminator.state_dict()
        saved["amp_optimizer_state_dict"] = self.amp_optimizer.state_dict()
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        iteration = super().load(loaded_dict, load_cfg, strict)
        if load_cfg is None or load_cfg.get("amp", True):
            self.discriminator.load_state_dict(loaded_dict["amp_discriminator_state_dict"], strict=strict)
            if load_cfg is None or load_cfg.get("optimizer"):
                self.amp_optimizer.load_state_dict(loaded_dict["amp_optimizer_state_dict"])
        return iteration

    def broadcast_parameters(self) -> None:
        super().broadcast_parameters()
        for tensor in self.discriminator.state_dict().values():
            torch.distributed.broadcast(tensor, src=0)
