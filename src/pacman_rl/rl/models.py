"""A camera policy's network with a convolutional encoder over its stacked depth frames.

``DepthConvModel`` is an rsl-rl ``MLPModel`` (the same constructor, distribution, normaliser and
export interface, reached through the model's ``class_name``) for an observation laid out as the
contract says: the proprioceptive history first, then K masked depth frames of 9 × 16, newest
first. The proprioceptive part goes through the running normaliser; the depth frames, already in
[0, 1] with empty pixels at exactly 1, go unnormalised, as nearness 1 − d, through two 3 × 3
convolutions (the frames as channels, the second with stride 2) into a small latent; the MLP head
reads both. A ball a few pixels wide is then the same pattern wherever it is in the image, which
an MLP over 576 separate pixels must learn pixel by pixel. The export (``as_jit``) takes the same flat observation, so
``policy.json``, the deploy loop and the benchmark see no difference.
"""

from __future__ import annotations

import torch
import torch.nn as nn
from rsl_rl.models import MLPModel
from rsl_rl.modules import EmpiricalNormalization
from rsl_rl.utils import resolve_nn_activation
from tensordict import TensorDict


class DepthEncoder(nn.Module):
    """(N, K·H·W) stacked depth frames → (N, latent): conv layers over the frames as channels, fed
    the nearness ``1 − d`` (empty pixels 0, the ball a bump that grows as it nears), so the
    convolutions see a zero background."""

    def __init__(self, frames: int, height: int, width: int, channels: tuple[int, ...], latent: int,
                 activation: str):
        super().__init__()
        self.frames, self.height, self.width = frames, height, width
        layers: list[nn.Module] = []
        c_in, h, w = frames, height, width
        for i, c_out in enumerate(channels):
            stride = 1 if i == 0 else 2
            layers += [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1), resolve_nn_activation(activation)]
            c_in, h, w = c_out, (h - 1) // stride + 1, (w - 1) // stride + 1
        layers += [nn.Flatten(), nn.Linear(c_in * h * w, latent), resolve_nn_activation(activation)]
        self.net = nn.Sequential(*layers)

    def forward(self, depth: torch.Tensor) -> torch.Tensor:
        return self.net(1.0 - depth.reshape(-1, self.frames, self.height, self.width))


class DepthConvModel(MLPModel):
    """The MLP model with the depth frames of its input encoded by ``depth_encoder`` (module docstring)."""

    def __init__(self, obs: TensorDict, obs_groups: dict[str, list[str]], obs_set: str, output_dim: int,
                 depth_start: int, frames: int, height: int = 9, width: int = 16,
                 channels: tuple[int, ...] | list[int] = (16, 32), latent: int = 128, **kwargs):
        self.depth_start, self.frames, self.height, self.width = int(depth_start), int(frames), height, width
        self.latent = int(latent)
        super().__init__(obs, obs_groups, obs_set, output_dim, **kwargs)
        depth_dim = self.obs_dim - self.depth_start
        if depth_dim != frames * height * width:
            raise ValueError(f"DepthConvModel: {depth_dim} inputs after the proprioceptive {self.depth_start}, "
                             f"expected {frames} frames of {height} x {width}")
        if self.obs_normalization:  # the proprioceptive part only: the depth is in [0, 1] already
            self.obs_normalizer = EmpiricalNormalization(self.depth_start)
        self.encoder = DepthEncoder(frames, height, width, tuple(channels), self.latent,
                                    kwargs.get("activation", "elu"))

    def _get_latent_dim(self) -> int:
        return self.depth_start + self.latent

    def get_latent(self, obs: TensorDict, masks=None, hidden_state=None) -> torch.Tensor:
        x = torch.cat([obs[g] for g in self.obs_groups], dim=-1)
        d = self.depth_start
        return torch.cat([self.obs_normalizer(x[:, :d]), self.encoder(x[:, d:])], dim=-1)

    def update_normalization(self, obs: TensorDict) -> None:
        if self.obs_normalization:
            x = torch.cat([obs[g] for g in self.obs_groups], dim=-1)
            self.obs_normalizer.update(x[:, : self.depth_start])

    def as_jit(self) -> nn.Module:
        return _TorchDepthConvModel(self)


class _TorchDepthConvModel(nn.Module):
    """The exportable (TorchScript) copy: flat observation → deterministic action."""

    def __init__(self, model: DepthConvModel):
        super().__init__()
        import copy

        self.depth_start = model.depth_start
        self.input_size = model.obs_dim
        """The flat observation's size (``contract.policy_input_size`` reads it)."""
        self.obs_normalizer = copy.deepcopy(model.obs_normalizer)
        self.encoder = copy.deepcopy(model.encoder)
        self.mlp = copy.deepcopy(model.mlp)
        self.deterministic_output = (model.distribution.as_deterministic_output_module()
                                     if model.distribution is not None else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = self.depth_start
        latent = torch.cat([self.obs_normalizer(x[:, :d]), self.encoder(x[:, d:])], dim=-1)
        return self.deterministic_output(self.mlp(latent))

    @torch.jit.export
    def reset(self) -> None:
        pass
