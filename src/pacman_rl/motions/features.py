"""AMP discriminator features (SPEC §5) and the expert data: (s, s′) pairs from the motion clips.

``amp_features`` is the one definition both sides use: the environment calls it on the
simulator's body arrays, ``MotionLibrary`` on the clips'. It is pure batched torch and must not
import the simulator; clips are read through ``motions.clip`` (NumPy) and converted here.

Feature layout of one state, F = 15 K + 4 = 199 for the K = 13 key bodies of
``g1.AMP_KEY_BODIES`` (term-major: all key bodies of a term, in that order, then the next term),
everything in the anchor frame (``g1.TORSO_BODY``, torso_link) — R_a is its orientation, p_a its
position:

| slice | size | term |
|---|---|---|
| [0, 3K) | 3K | key body positions R_aᵀ (p_k − p_a), m |
| [3K, 9K) | 6K | key body orientations R_aᵀ R_k, first two columns (6-D rotation) |
| [9K, 12K) | 3K | key body linear velocities R_aᵀ v_k (world velocity of the body origin), m/s |
| [12K, 15K) | 3K | key body angular velocities R_aᵀ ω_k (world ω), rad/s |
| 15K | 1 | anchor height above the floor p_a,z, m |
| [15K + 1, 15K + 4) | 3 | gravity direction in the anchor frame R_aᵀ (0, 0, −1) |

So the features do not change under a yaw rotation or a horizontal translation of the whole
robot, while height and tilt relative to the ground stay visible to the discriminator.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from pacman_rl import PROJECT_ROOT
from pacman_rl.motions.clip import CONTROL_FPS, ClipError, MotionClip, robot_body_names
from pacman_rl.robot import g1
from pacman_rl.rotations import matrix_to_6d, projected_gravity, quat_to_matrix

MOTION_DIR = PROJECT_ROOT / "motions"
"""The project's reference clips (``scripts/make_motions.py`` writes them)."""
FEATURES_PER_KEY_BODY = 15
"""Position 3 + 6-D rotation 6 + linear velocity 3 + angular velocity 3."""
ANCHOR_FEATURES = 4
"""Anchor height 1 + gravity direction 3."""


def amp_feature_dim(num_key_bodies: int = len(g1.AMP_KEY_BODIES)) -> int:
    """F, the size of one state's features (199 for the 13 key bodies)."""
    return FEATURES_PER_KEY_BODY * num_key_bodies + ANCHOR_FEATURES


def amp_body_ids(body_names: Sequence[str]) -> tuple[list[int], int]:
    """Indices of ``g1.AMP_KEY_BODIES`` and of the anchor (torso) along a body axis named ``body_names``."""
    names = list(body_names)
    missing = [b for b in (*g1.AMP_KEY_BODIES, g1.TORSO_BODY) if b not in names]
    if missing:
        raise KeyError(f"AMP bodies {missing} not among the given bodies")
    return [names.index(b) for b in g1.AMP_KEY_BODIES], names.index(g1.TORSO_BODY)


def amp_features(body_pos_w: torch.Tensor, body_quat_w: torch.Tensor, body_lin_vel_w: torch.Tensor,
                 body_ang_vel_w: torch.Tensor, key_ids: torch.Tensor | Sequence[int], anchor_id: int) -> torch.Tensor:
    """(B, F) AMP features of one state per row (layout: module docstring).

    body_pos_w (B, N, 3), body_quat_w (B, N, 4, w x y z), body_lin_vel_w (B, N, 3) and
    body_ang_vel_w (B, N, 3) are world-frame arrays over N bodies; ``key_ids`` (K,) and
    ``anchor_id`` index that body axis.
    """
    key = torch.as_tensor(key_ids, device=body_pos_w.device, dtype=torch.long)
    batch = body_pos_w.shape[0]
    anchor_pos = body_pos_w[:, anchor_id]  # (B, 3)
    anchor_quat = body_quat_w[:, anchor_id]  # (B, 4)
    rot_t = quat_to_matrix(anchor_quat).transpose(-1, -2).unsqueeze(1)  # (B, 1, 3, 3) world → anchor

    def to_anchor(v):  # (B, K, 3) world vectors → anchor frame
        return (rot_t @ v.unsqueeze(-1)).squeeze(-1)

    pos_b = to_anchor(body_pos_w[:, key] - anchor_pos.unsqueeze(1))  # (B, K, 3)
    rot_b = matrix_to_6d(rot_t @ quat_to_matrix(body_quat_w[:, key]))  # (B, K, 6)
    lin_b = to_anchor(body_lin_vel_w[:, key])
    ang_b = to_anchor(body_ang_vel_w[:, key])
    return torch.cat([
        pos_b.reshape(batch, -1), rot_b.reshape(batch, -1), lin_b.reshape(batch, -1), ang_b.reshape(batch, -1),
        anchor_pos[:, 2:3], projected_gravity(anchor_quat),
    ], dim=-1)


def clip_features(clip: MotionClip, device: str | torch.device = "cpu") -> torch.Tensor:
    """(T, F) float32 features of every frame of ``clip`` (bodies in ``robot_body_names()`` order)."""
    key_ids, anchor = amp_body_ids(robot_body_names())

    def t(x):
        return torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)

    return amp_features(t(clip.body_pos_w), t(clip.body_quat_w), t(clip.body_lin_vel_w), t(clip.body_ang_vel_w),
                        key_ids, anchor)


def clip_transitions(clip: MotionClip, device: str | torch.device = "cpu") -> torch.Tensor:
    """(T − 1, 2F) expert pairs (s_t, s_{t+1}) of consecutive frames of ``clip`` at its own frame rate."""
    feats = clip_features(clip, device)
    return torch.cat([feats[:-1], feats[1:]], dim=-1)


class MotionLibrary:
    """Every clip of a folder at the control rate: one tensor of (s, s′) pairs to sample from (the
    discriminator's expert data) and the robot state of every frame (reference-state init).

    Clips at another frame rate are resampled to ``fps`` on load (``MotionClip.resample``), so a
    pair spans one control step like the environment's. Sampling is uniform over all pairs and
    frames, so a clip counts in proportion to its duration. ``load_motion_library`` shares one
    library per folder and device between the environment and the discriminator.
    """

    def __init__(self, folder: str | Path | None = None, device: str | torch.device = "cpu",
                 fps: float = CONTROL_FPS):
        self.folder = Path(folder) if folder else MOTION_DIR
        if not self.folder.is_dir():
            raise FileNotFoundError(f"motion folder not found: {self.folder} (regenerate the project's clips "
                                    f"with: python scripts/make_motions.py)")
        files = sorted(self.folder.glob("*.npz"))
        if not files:
            raise FileNotFoundError(f"no motion clips (*.npz) in {self.folder} (regenerate the project's clips "
                                    f"with: python scripts/make_motions.py)")
        self.device = torch.device(device)
        self.fps = float(fps)
        self.clips = [MotionClip.load(f) for f in files]
        for i, clip in enumerate(self.clips):
            if clip.fps != self.fps:
                self.clips[i] = clip.resample(self.fps)
        self.names = [c.name for c in self.clips]
        pairs = [clip_transitions(c, self.device) for c in self.clips]
        self.pairs = torch.cat(pairs, dim=0)  # (M, 2F)
        """All expert pairs of all clips, float32 on ``device``."""
        self.clip_of_pair = torch.cat([torch.full((len(p),), i, device=self.device) for i, p in enumerate(pairs)])
        """(M,) index into ``clips`` of every pair."""

        def cat(get):
            return torch.cat([torch.as_tensor(np.asarray(get(c), dtype=np.float32), device=self.device)
                              for c in self.clips], dim=0)

        self.states = {
            "root_height": cat(lambda c: c.root_pos[:, 2]),  # (S,) m
            "root_quat": cat(lambda c: c.root_quat),  # (S, 4) w x y z
            "joint_pos": cat(lambda c: c.joint_pos),  # (S, 29) rad
            "joint_vel": cat(lambda c: c.joint_vel),  # (S, 29) rad/s
            "root_lin_vel_w": cat(lambda c: c.body_lin_vel_w[:, 0]),  # (S, 3) m/s
            "root_ang_vel_w": cat(lambda c: c.body_ang_vel_w[:, 0]),  # (S, 3) rad/s
        }
        """The robot state of every frame of every clip (S frames), world frame as recorded."""
        self.feature_dim = amp_feature_dim()
        """F, the features of one state (a pair has 2F)."""
        if self.pairs.shape[1] != 2 * self.feature_dim:
            raise ClipError(str(self.folder), f"features have {self.pairs.shape[1] // 2} values per state, "
                                              f"expected {self.feature_dim}")

    @property
    def num_pairs(self) -> int:
        return len(self.pairs)

    @property
    def duration(self) -> float:
        """Total duration of the clips, s."""
        return sum(c.duration for c in self.clips)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(n, 2F) random expert pairs (with replacement); ``generator`` must live on ``device``."""
        idx = torch.randint(0, self.num_pairs, (n,), device=self.device, generator=generator)
        return self.pairs[idx]

    def sample_states(self, n: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """``n`` random frames' robot states (with replacement), keyed as ``states``."""
        num = self.states["root_height"].shape[0]
        idx = torch.randint(0, num, (n,), device=self.device, generator=generator)
        return {k: v[idx] for k, v in self.states.items()}


@functools.lru_cache(maxsize=4)
def _cached_library(folder: str, device: str) -> MotionLibrary:
    return MotionLibrary(folder or None, device=device)


def load_motion_library(folder: str | Path | None = None, device: str | torch.device = "cpu") -> MotionLibrary:
    """The ``MotionLibrary`` of ``folder`` (default: the project's ``motions/``) on ``device``, loaded
    once per process (the environment's reference-state init and the discriminator share it)."""
    return _cached_library(str(folder or ""), str(torch.device(device)))
