"""Distillation of a state-oracle teacher into a perception student by DAgger.

Owns the teacher (``TeacherPolicy``: the TorchScript export of a trained state cell, as shipped in
``policies/<cell>/export``), the teacher-action mixing schedule, the aggregated dataset and
``DAgger``: rsl-rl's ``Distillation`` in which the student acts (its mean action, mixed with the
teacher's with a probability β that decays linearly from 1 to 0 over ``mix_iterations`` updates),
the teacher labels every visited state, and the student's mean is fitted (MSE) on minibatches
drawn across the recent rollouts' states (``AggregatedDataset``). The environment provides the ``teacher``
observation group — the state oracle's actor observation of the same worlds — next to the
student's ``actor`` group; rewards are computed and logged as in RL, and the student is exported
like any policy. ``pacman-train`` uses this when ``train.distill.teacher`` names a teacher.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
import torch.nn as nn
from rsl_rl.algorithms import Distillation
from tensordict import TensorDict


def resolve_teacher(path: str | Path) -> Path:
    """The export folder of a teacher given as ``policies/<cell>``, a run directory, an export
    folder or a ``policy.pt`` (``contract.resolve_export``)."""
    from pacman_rl.contract import resolve_export

    return resolve_export(path, "train.distill.teacher")


def teacher_metadata(path: str | Path) -> dict:
    """``policy.json`` of the teacher at ``path`` (see ``resolve_teacher``)."""
    return json.loads((resolve_teacher(path) / "policy.json").read_text())


class TeacherPolicy(nn.Module):
    """A frozen exported policy acting on one observation group (``teacher``), with the model
    interface rsl-rl's ``Distillation`` calls (``reset``, hidden states: no-ops)."""

    def __init__(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, output_dim: int,
                 path: str = ""):
        super().__init__()
        from pacman_rl.contract import load_policy

        self.groups = list(obs_groups[obs_set])
        self.module, self.meta = load_policy(resolve_teacher(path) / "policy.pt")
        size = sum(obs[g].shape[-1] for g in self.groups)
        if self.meta.get("obs_dim") != size:
            raise ValueError(f"train.distill.teacher {path}: the policy takes {self.meta.get('obs_dim')} inputs, "
                             f"the '{'+'.join(self.groups)}' observation has {size}")
        for p in self.module.parameters():
            p.requires_grad_(False)

    def forward(self, obs: TensorDict) -> torch.Tensor:
        x = torch.cat([obs[g] for g in self.groups], dim=-1)
        return self.module(x)

    def reset(self, dones=None, hidden_state=None) -> None:
        pass

    def get_hidden_state(self):
        return None

    def detach_hidden_state(self, dones=None) -> None:
        pass


class AggregatedDataset:
    """The DAgger dataset: a ring buffer of (student observation, teacher action) pairs on the
    learner's device, the most recent ``size`` states the rollouts visited (whoever acted), the
    observations in fp16. ``sample`` draws uniformly over all of it, across rollouts."""

    def __init__(self, size: int, obs_dim: int, action_dim: int, device, obs_dtype=torch.float16):
        self.size = int(size)
        self.obs = torch.zeros(self.size, obs_dim, dtype=obs_dtype, device=device)
        self.actions = torch.zeros(self.size, action_dim, device=device)
        self.cursor = 0
        """Where the next state is written."""
        self.count = 0
        """States held (≤ ``size``)."""

    def add(self, obs: torch.Tensor, actions: torch.Tensor) -> None:
        """Append (B, D) observations and their (B, A) teacher actions, overwriting the oldest."""
        if obs.shape[0] > self.size:  # more than it holds: keep the newest
            obs, actions = obs[-self.size :], actions[-self.size :]
        rows = (self.cursor + torch.arange(obs.shape[0], device=self.obs.device)) % self.size
        self.obs[rows] = obs.to(self.obs.dtype)
        self.actions[rows] = actions
        self.cursor = (self.cursor + obs.shape[0]) % self.size
        self.count = min(self.count + obs.shape[0], self.size)

    def newest(self, n: int) -> torch.Tensor:
        """(≤ n, D) the last ``n`` observations added, float32."""
        n = min(n, self.count)
        rows = (self.cursor - 1 - torch.arange(n, device=self.obs.device)) % self.size
        return self.obs[rows].float()

    def sample(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, D) observations (float32) and (n, A) teacher actions, drawn uniformly with replacement."""
        rows = torch.randint(0, self.count, (n,), device=self.obs.device)
        return self.obs[rows].float(), self.actions[rows]


def cosine_learning_rate(update: int, initial: float, final: float, iterations: int) -> float:
    """The step size after ``update`` updates: cosine from ``initial`` to ``final`` over
    ``iterations`` updates, ``final`` after (``iterations`` ≤ 0: ``initial`` throughout)."""
    if iterations <= 0:
        return initial
    u = min(update / iterations, 1.0)
    return final + 0.5 * (initial - final) * (1.0 + math.cos(math.pi * u))


class DAgger(Distillation):
    """DAgger proper on rsl-rl's ``Distillation``: the executed action is the teacher's with
    probability β (per world and step), else the student's mean, β = max(0, 1 − updates /
    ``mix_iterations``); every visited state goes into the aggregated dataset with the teacher's
    action as its label, whoever acted; each update takes ``ceil(reuse × new states /
    batch_size)`` gradient steps on minibatches drawn across the whole dataset (MSE on the
    student's mean), at a step size that decays by a cosine over ``decay_iterations``. The
    dataset lives only in memory: a resumed run starts it anew."""

    def __init__(self, student, teacher, storage, mix_iterations: int = 100, dataset_size: int = 262144,
                 batch_size: int = 1024, reuse: float = 4.0, final_learning_rate: float = 1e-4,
                 decay_iterations: int = 2500, **kwargs):
        kwargs.update(num_learning_epochs=1, gradient_length=1)  # rsl-rl's rollout passes are not used
        super().__init__(student, teacher, storage, **kwargs)
        self.teacher_loaded = True  # the teacher is an export, complete at construction
        self.mix_iterations = int(mix_iterations)
        self.batch_size = int(batch_size)
        self.reuse = float(reuse)
        self.initial_learning_rate = self.learning_rate
        self.final_learning_rate = float(final_learning_rate)
        self.decay_iterations = int(decay_iterations)
        if len(self.student.obs_groups) != 1:
            raise ValueError(f"DAgger: the student reads one observation group, not {self.student.obs_groups}")
        self.group = self.student.obs_groups[0]
        self.dataset = AggregatedDataset(dataset_size or storage.num_transitions_per_env * storage.num_envs,
                                         self.student.obs_dim, storage.actions.shape[-1], self.device)
        self.new_states = 0
        """States added since the last update."""

    @property
    def teacher_mix(self) -> float:
        """β, the probability that the teacher's action is executed, for the coming rollout."""
        if self.mix_iterations <= 0:
            return 0.0
        return max(0.0, 1.0 - self.num_updates / self.mix_iterations)

    def act(self, obs: TensorDict) -> torch.Tensor:
        self.student(obs, stochastic_output=True)  # updates the distribution (its std is logged)
        student = self.student.output_mean.detach()
        teacher = self.teacher(obs).detach()
        self.transition.observations = obs
        self.transition.privileged_actions = teacher
        use_teacher = torch.rand(student.shape[0], 1, device=student.device) < self.teacher_mix
        return torch.where(use_teacher, teacher, student)

    def process_env_step(self, obs: TensorDict, rewards: torch.Tensor, dones: torch.Tensor, extras: dict) -> dict:
        """Add the state the student acted in, labelled by the teacher, to the dataset."""
        seen = self.transition.observations[self.group]
        self.dataset.add(seen, self.transition.privileged_actions)
        self.new_states += seen.shape[0]
        self.transition.clear()
        self.student.reset(dones)
        return {"Training/mean_reward": rewards}

    def update(self) -> tuple[dict[str, float], dict[str, float]]:
        mix = self.teacher_mix
        self.learning_rate = cosine_learning_rate(self.num_updates, self.initial_learning_rate,
                                                  self.final_learning_rate, self.decay_iterations)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate
        self.num_updates += 1
        steps = max(1, math.ceil(self.reuse * self.new_states / self.batch_size))
        # the normaliser follows the states of this iteration's rollouts, as rsl-rl's does
        self.student.update_normalization(TensorDict({self.group: self.dataset.newest(self.new_states)},
                                                     batch_size=[min(self.new_states, self.dataset.count)]))
        self.new_states = 0
        total = torch.zeros((), device=self.device)
        for _ in range(steps):
            obs, target = self.dataset.sample(self.batch_size)
            with torch.amp.autocast(device_type=torch.device(self.device).type, enabled=self.use_mixed_precision,
                                    dtype=torch.bfloat16):
                loss = self.loss_fn(self.student(TensorDict({self.group: obs}, batch_size=[obs.shape[0]])), target)
            self.optimizer.zero_grad()
            loss.backward()
            if self.is_multi_gpu:
                self.reduce_parameters()
            if self.max_grad_norm:
                nn.utils.clip_grad_norm_(self.student.parameters(), self.max_grad_norm)
            self.optimizer.step()
            total += loss.detach()
        stats = {"Optimizer/learning_rate": self.learning_rate, "Distillation/teacher_mix": mix,
                 "Distillation/gradient_steps": steps, "Distillation/dataset_states": self.dataset.count}
        if self.student.distribution is not None:
            stats["Model/mean_policy_std"] = self.student.output_std.mean().item()
        return {"behavior": (total / steps).item()}, stats

    def save(self) -> dict:
        saved = super().save()
        saved["dagger_updates"] = self.num_updates
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        resumed = super().load(loaded_dict, load_cfg, strict)
        if resumed and "dagger_updates" in loaded_dict:
            self.num_updates = int(loaded_dict["dagger_updates"])
        return resumed
