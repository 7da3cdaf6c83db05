"""Distillation of a state-oracle teacher into a perception student by DAgger.

Owns the teacher (``TeacherPolicy``: the TorchScript export of a trained state cell, as shipped in
``policies/<cell>/export``), the teacher-action mixing schedule and ``DAgger``: rsl-rl's
``Distillation`` in which the student acts (its mean action, mixed with the teacher's with a
probability β that decays linearly from 1 to 0 over ``mix_iterations`` updates) and the teacher
labels every visited state (MSE on the mean action). The environment provides the ``teacher``
observation group — the state oracle's actor observation of the same worlds — next to the
student's ``actor`` group; rewards are computed and logged as in RL, and the student is exported
like any policy. ``pacman-train`` uses this when ``train.distill.teacher`` names a teacher.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn
from rsl_rl.algorithms import Distillation
from tensordict import TensorDict


def resolve_teacher(path: str | Path) -> Path:
    """The export folder (``policy.pt`` + ``policy.json``) of a teacher given as ``policies/<cell>``,
    a run directory, an export folder or a ``policy.pt``."""
    p = Path(path)
    for candidate in (p, p / "export", p.parent if p.suffix == ".pt" else None):
        if candidate is not None and (candidate / "policy.pt").is_file() and (candidate / "policy.json").is_file():
            return candidate
    raise FileNotFoundError(f"train.distill.teacher: no exported policy (policy.pt + policy.json) at {path} "
                            "or in its export/ folder")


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


class DAgger(Distillation):
    """DAgger on rsl-rl's ``Distillation``: the executed action is the teacher's with probability β
    (per world and step), else the student's mean; β = max(0, 1 − updates / ``mix_iterations``).
    The loss is the MSE between the student's mean and the teacher's action on every visited
    state, whoever acted."""

    def __init__(self, student, teacher, storage, mix_iterations: int = 100, **kwargs):
        super().__init__(student, teacher, storage, **kwargs)
        self.teacher_loaded = True  # the teacher is an export, complete at construction
        self.mix_iterations = int(mix_iterations)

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
        self.transition.actions = student
        self.transition.privileged_actions = teacher
        self.transition.observations = obs
        use_teacher = torch.rand(student.shape[0], 1, device=student.device) < self.teacher_mix
        return torch.where(use_teacher, teacher, student)

    def update(self) -> tuple[dict[str, float], dict[str, float]]:
        mix = self.teacher_mix
        losses, stats = super().update()
        stats["Distillation/teacher_mix"] = mix
        return losses, stats

    def save(self) -> dict:
        saved = super().save()
        saved["dagger_updates"] = self.num_updates
        return saved

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        resumed = super().load(loaded_dict, load_cfg, strict)
        if resumed and "dagger_updates" in loaded_dict:
            self.num_updates = int(loaded_dict["dagger_updates"])
        return resumed
