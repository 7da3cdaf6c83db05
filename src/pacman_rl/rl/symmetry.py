"""Left/right mirroring of the G1's actions and observations, for rsl-rl's symmetry extension.

Owns the mirror maps of the sagittal-plane reflection M = diag(1, −1, 1) (world y → −y): the joint
permutation and signs, derived from the MJCF's joint axes, and one (index, sign) table per
observation group, built once per env from its layouts (``contract.actor_layout``, the
privileged terms, the AMP features). Mirroring a batch is then one gather and one sign flip per
group — no Python loop over samples, so it runs inside the learner's (possibly captured) update on
16k-row GPU batches. This module reads the env's layouts and model; it must not step the
simulator or change the env.

How each kind of quantity mirrors (body frames mirror as R → M R M, so the same rules hold in the
pelvis, heading or anchor frame as in the world):

- polar vectors (positions, linear velocities, gravity, the heading-frame ball): v → M v;
- axial vectors (angular velocities): ω → det(M) M ω = −M ω, i.e. (−ωx, ωy, −ωz);
- rotations R → M R M; in the 6-D form (first two columns, ``rotations.matrix_to_6d``) the first
  column mirrors as a polar vector (M R M e_x = M r_x), the second as minus one (M R M e_y = −M r_y);
- a hinge of axis a turned by θ mirrors to a turn by θ about −M a (an axis is axial): its
  counterpart reads +θ where its axis is −M a (pitch joints, knees, elbows) and −θ where it is M a
  (roll and yaw joints); joints on the plane (waist) are their own counterpart;
- the command (vx, vy, ωz) → (vx, −vy, −ωz); the gimbal pitch, ball radius and visibility flag stay;
- a depth frame (9 × 16, row-major) has its columns reversed: the head camera sits on the plane.

Exactness rests on the model being mirror-symmetric; the G1 MJCF is to ~1e-5 m (the shoulder
mounts sit at y = +0.10022 / −0.10021 m), which ``tests/test_symmetry.py`` measures.

Use: ``data_augmentation`` is rsl-rl's ``data_augmentation_func`` (``symmetry_cfg`` of PPO or SAC:
``"pacman_rl.rl.symmetry:data_augmentation"``); ``mirror_observations`` and ``mirror_actions`` give
the mirrored copies alone; ``mirror_amp_features`` mirrors AMP features or (s, s′) pairs.
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from pacman_rl.contract import (
    DEPTH_SLOT,
    FRAME_SIZE,
    FRAME_W,
    GIMBAL_TERM,
    ORACLE_TERMS,
    PROPRIO_TERMS,
    Slot,
    actor_layout,
)
from pacman_rl.motions.features import amp_feature_dim
from pacman_rl.robot import g1

POLAR = (1.0, -1.0, 1.0)
"""Component signs of a mirrored polar vector (x, y, z)."""
AXIAL = (-1.0, 1.0, -1.0)
"""Component signs of a mirrored axial vector (angular velocity)."""
ROT6D = POLAR + AXIAL
"""Component signs of a mirrored 6-D rotation (first column, then second column)."""
COMMAND = (1.0, -1.0, -1.0)
"""Component signs of a mirrored twist command (vx, vy, ωz)."""

PRIVILEGED_TERMS: tuple[tuple[str, tuple[float, ...], bool], ...] = (
    ("ball_pos_h", POLAR, False),
    ("ball_vel_h", POLAR, False),
    ("ball_radius", (1.0,), False),
    ("ball_visible", (1.0,), False),
    ("base_lin_vel_b", POLAR, False),
    ("link_pos_b", POLAR, True),
    ("link_rot_b", ROT6D, True),
    ("link_lin_vel_b", POLAR, True),
    ("link_ang_vel_b", AXIAL, True),
)
"""The ``privileged`` group, in order (``envs.observations.Observations.privileged``):
(name, component signs, one entry per link of ``robot_bodies[1:]``)."""


# ---------------------------------------------------------------------------- the joints

def joint_mirror(model: mujoco.MjModel, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """(perm, sign), each (29,) in policy order: the mirrored robot's joint i reads
    ``sign[i] · q[perm[i]]``.

    Derived from the joint axes and anchors in the world at the model's zero pose (joint angles
    zero, pelvis upright: a mirror-symmetric pose): ``perm`` pairs left_* with right_* by name, and
    ``sign`` is +1 where the counterpart's axis is −M a (the mirror of the axial axis a), −1 where it
    is M a. Raises ValueError naming the joint where neither holds or the anchors are not mirrors.
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in g1.JOINT_NAMES]
    if min(ids) < 0:
        raise ValueError(f"model lacks joints {[n for n, i in zip(g1.JOINT_NAMES, ids) if i < 0]}")
    m = np.array(POLAR)
    perm = np.array([g1.JOINT_NAMES.index(g1.mirror_name(name)) for name in g1.JOINT_NAMES])
    sign = np.zeros(g1.NUM_JOINTS)
    for i, j in enumerate(perm):
        axis, axis_cp = data.xaxis[ids[i]], data.xaxis[ids[j]]
        mirrored = -m * axis  # the axial axis of the mirrored turn
        if np.abs(axis_cp - mirrored).max() < tol:
            sign[i] = 1.0
        elif np.abs(axis_cp + mirrored).max() < tol:
            sign[i] = -1.0
        else:
            raise ValueError(f"{g1.JOINT_NAMES[i]}: axis {axis} has no mirrored counterpart "
                             f"({g1.JOINT_NAMES[j]} axis {axis_cp})")
        if np.abs(data.xanchor[ids[j]] - m * data.xanchor[ids[i]]).max() > tol:
            raise ValueError(f"{g1.JOINT_NAMES[i]}: anchor {data.xanchor[ids[i]]} is not the mirror of "
                             f"{g1.JOINT_NAMES[j]}'s {data.xanchor[ids[j]]}")
    return perm, sign


@functools.cache
def _g1_joint_mirror() -> tuple[np.ndarray, np.ndarray]:
    return joint_mirror(mujoco.MjModel.from_xml_path(str(g1.G1_XML)))


def body_mirror(model: mujoco.MjModel, bodies: Sequence[int]) -> np.ndarray:
    """(B,) position along ``bodies`` of each body's mirrored counterpart (left_* ↔ right_*)."""
    names = [model.body(b).name for b in bodies]
    missing = [n for n in names if g1.mirror_name(n) not in names]
    if missing:
        raise ValueError(f"bodies without a mirrored counterpart: {missing}")
    return np.array([names.index(g1.mirror_name(n)) for n in names])


# ---------------------------------------------------------------------------- one group's table

class GroupMirror:
    """x ↦ x[..., index] with the sign flipped where ``flip``: one observation group's mirror.

    Built from blocks (``add``); ``check`` verifies that every entry is covered once and that the
    map is an involution. Device copies are made on first use per device (outside any capture:
    rsl-rl's CUDA-graph wrappers run eagerly first).
    """

    def __init__(self, dim: int, name: str):
        self.name = name
        self.dim = dim
        self.index = np.full(dim, -1)
        self.sign = np.ones(dim)
        self._device: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}

    def add(self, start: int, frames: int, item_perm: Sequence[int], comp_sign: Sequence[float],
            item_sign: Sequence[float] | None = None) -> int:
        """A block at ``start`` of ``frames`` frames × len(item_perm) items × len(comp_sign)
        components: mirrored item i reads item ``item_perm[i]``, component k times ``comp_sign[k]``
        (and ``item_sign[i]``). Returns the block's end."""
        item_perm = np.asarray(item_perm)
        n, c = len(item_perm), len(comp_sign)
        item_sign = np.ones(n) if item_sign is None else np.asarray(item_sign, dtype=float)
        f = np.arange(frames)[:, None, None]
        i = np.arange(n)[None, :, None]
        k = np.arange(c)[None, None, :]
        dest = start + (f * n + i) * c + k
        self.index[dest.ravel()] = (start + (f * n + item_perm[i]) * c + k).ravel()
        self.sign[dest.ravel()] = np.broadcast_to(np.asarray(comp_sign)[k] * item_sign[i], dest.shape).ravel()
        return start + frames * n * c

    def check(self) -> GroupMirror:
        if (self.index < 0).any():
            raise ValueError(f"symmetry: group {self.name!r} entries {np.flatnonzero(self.index < 0)[:8]}… unmapped")
        if not (np.array_equal(self.index[self.index], np.arange(self.dim))
                and (self.sign[self.index] * self.sign == 1).all()):
            raise ValueError(f"symmetry: group {self.name!r} mirror is not an involution")
        return self

    def _tensors(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        if device not in self._device:
            self._device[device] = (torch.as_tensor(self.index, device=device),
                                    torch.as_tensor(self.sign < 0, device=device))
        return self._device[device]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.shape[-1] != self.dim:
            raise ValueError(f"symmetry: group {self.name!r} has {x.shape[-1]} values, its mirror expects {self.dim}")
        index, flip = self._tensors(x.device)
        gathered = x.index_select(-1, index)
        return torch.where(flip, -gathered, gathered)


def joint_table(perm, sign) -> GroupMirror:
    """The mirror of a (..., 29) joint-space vector (actions, joint angles, joint velocities)."""
    table = GroupMirror(g1.NUM_JOINTS, "actions")
    table.add(0, 1, perm, (1.0,), sign)
    return table.check()


def _proprio_blocks(table: GroupMirror, layout: dict[str, Slot], joint_perm, joint_sign) -> None:
    signs = {"base_ang_vel": AXIAL, "projected_gravity": POLAR, "command": COMMAND, GIMBAL_TERM[0]: (1.0,)}
    for name, _ in (*PROPRIO_TERMS, GIMBAL_TERM):
        if name not in layout:
            continue
        s = layout[name]
        if name in signs:
            table.add(s.start, s.frames, [0], signs[name])
        else:  # joint_pos, joint_vel, last_action: the action mirror
            table.add(s.start, s.frames, joint_perm, (1.0,), joint_sign)


def actor_mirror(layout: dict[str, Slot], joint_perm, joint_sign, name: str = "actor") -> GroupMirror:
    """The mirror of an actor vector of ``layout`` (``contract.actor_layout``, any perception mode)."""
    known = {n for n, _ in (*PROPRIO_TERMS, GIMBAL_TERM, *ORACLE_TERMS)} | {DEPTH_SLOT}
    unknown = set(layout) - known
    if unknown:
        raise ValueError(f"symmetry: actor layout terms {sorted(unknown)} have no mirror rule")
    table = GroupMirror(max(s.stop for s in layout.values()), name)
    _proprio_blocks(table, layout, joint_perm, joint_sign)
    for term, _ in ORACLE_TERMS:
        if term in layout:
            table.add(layout[term].start, layout[term].frames, [0], POLAR)
    if DEPTH_SLOT in layout:
        s = layout[DEPTH_SLOT]
        rows, cols = np.divmod(np.arange(FRAME_SIZE), FRAME_W)
        table.add(s.start, s.frames, rows * FRAME_W + (FRAME_W - 1 - cols), (1.0,))
    return table


def amp_mirror(pairs: int = 1) -> GroupMirror:
    """The mirror of AMP features (``motions.features`` layout), ``pairs`` states side by side."""
    keys = g1.AMP_KEY_BODIES
    perm = [keys.index(g1.mirror_name(b)) for b in keys]
    f = amp_feature_dim(len(keys))
    table = GroupMirror(pairs * f, "amp")
    for p in range(pairs):
        at = p * f
        for signs in (POLAR, ROT6D, POLAR, AXIAL):  # positions, rotations, lin / ang velocities
            at = table.add(at, 1, perm, signs)
        at = table.add(at, 1, [0], (1.0,))  # anchor height
        table.add(at, 1, [0], POLAR)  # gravity in the anchor frame
    return table.check()


# ---------------------------------------------------------------------------- per env

class SymmetryTables:
    """Every observation group's mirror for one env, and the joint mirror; built once per env."""

    def __init__(self, env):
        env_cfg = env.cfg.env
        model, index = env.sim.mj_model, env.sim.index
        self.joint_perm, self.joint_sign = joint_mirror(model)
        perm, sign = self.joint_perm, self.joint_sign
        actor = actor_mirror(env.layout, perm, sign).check()
        links = np.asarray(index.robot_bodies[1:])  # the critic's links: robot bodies but the pelvis
        link_perm = body_mirror(model, links)
        dim = sum(len(signs) * (len(links) if per_link else 1) for _, signs, per_link in PRIVILEGED_TERMS)
        privileged, at = GroupMirror(dim, "privileged"), 0
        for _, signs, per_link in PRIVILEGED_TERMS:
            at = privileged.add(at, 1, link_perm if per_link else [0], signs)
        self.groups: dict[str, GroupMirror] = {"actor": actor, "privileged": privileged.check(), "amp": amp_mirror()}
        teacher = actor_layout(env_cfg.history, "state")
        self.groups["teacher"] = actor_mirror(teacher, perm, sign, "teacher").check()
        self.actions = joint_table(perm, sign)

    def observations(self, obs: TensorDict) -> TensorDict:
        unknown = [k for k in obs.keys() if k not in self.groups]
        if unknown:
            raise KeyError(f"symmetry: no mirror for observation group(s) {unknown} (known: "
                           f"{sorted(self.groups)}); add its rule to pacman_rl/rl/symmetry.py")
        return TensorDict({k: self.groups[k](obs[k]) for k in obs.keys()}, batch_size=obs.batch_size,
                          device=obs.device)


_TABLES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def symmetry_tables(env) -> SymmetryTables:
    """The env's mirror tables (built on first use, then cached for the env's lifetime)."""
    tables = _TABLES.get(env)
    if tables is None:
        tables = _TABLES[env] = SymmetryTables(env)
    return tables


# ---------------------------------------------------------------------------- the API

def mirror_observations(env, obs: TensorDict) -> TensorDict:
    """The mirrored copy of every group of ``obs`` (a TensorDict of ``env``'s groups; any batch
    shape). A group without a mirror rule raises KeyError naming it."""
    return symmetry_tables(env).observations(obs)


@functools.cache
def _g1_actions() -> GroupMirror:
    return joint_table(*_g1_joint_mirror())


def mirror_actions(actions: torch.Tensor) -> torch.Tensor:
    """(..., 29) mirrored actions (or joint angles relative to the default pose, joint velocities):
    left ↔ right, roll and yaw joints negated (signs from the G1 MJCF's joint axes).

    Exact for the env's actions because the default pose and the action scale are mirror-symmetric
    (``q_target = q_default + scale · a``); an action normalisation that is not odd about zero per
    joint (e.g. an affine map to asymmetric bounds) does not commute with it."""
    return _g1_actions()(actions)


def mirror_amp_features(features: torch.Tensor) -> torch.Tensor:
    """(..., k·F) mirrored AMP features of k states side by side (k = 1: one state, 2: (s, s′))."""
    f = amp_feature_dim()
    if features.shape[-1] % f:
        raise ValueError(f"symmetry: AMP features of width {features.shape[-1]} are not a multiple of {f}")
    return _amp_pairs(features.shape[-1] // f)(features)


@functools.cache
def _amp_pairs(k: int) -> GroupMirror:
    return amp_mirror(k)


def data_augmentation(env=None, obs: TensorDict | None = None, actions: torch.Tensor | None = None
                      ) -> tuple[TensorDict | None, torch.Tensor | None]:
    """rsl-rl's ``data_augmentation_func``: (obs, actions) with the originals first and their mirrored
    copies after (twice the batch); either argument may be None and is then returned as None."""
    obs_aug = None
    if obs is not None:
        if env is None:
            raise ValueError("symmetry: mirroring observations needs the env (its layouts)")
        obs_aug = torch.cat([obs, mirror_observations(env, obs)], dim=0)
    if actions is None:
        return obs_aug, None
    mirror = symmetry_tables(env).actions if env is not None else _g1_actions()
    return obs_aug, torch.cat([actions, mirror(actions)], dim=0)
