"""The observation contract between training and the robot: the actor observation's layout (SPEC
§5), the depth frame's size, pooling and normalisation, and the exported policy (TorchScript module
+ ``policy.json``).

One home for these facts: the training environment, the benchmark and the deploy side all import
them from here, so the robot builds exactly the observation the policy was trained on. This module
must not import warp, mujoco_warp or mujoco — the robot's computer runs it beside the policy
(a test imports the deploy side with those blocked). No ONNX. Files are written to a temporary
name and renamed, so a reader never sees half a policy. The export is TorchScript: torch 2.13
marks it deprecated in favour of ``torch.export``; it stays the format while rsl-rl exports the
same way and policies already exported load as they are (the tests silence that one notice).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pacman_rl.config import Config, SimCfg, TrackerCfg, config_to_dict
from pacman_rl.robot import g1
from pacman_rl.rotations import quat_to_matrix
from pacman_rl.switch import live_track

# ---------------------------------------------------------------------------- the actor layout

PROPRIO_TERMS: tuple[tuple[str, int], ...] = (
    ("base_ang_vel", 3),
    ("projected_gravity", 3),
    ("command", 3),
    ("joint_pos", g1.NUM_JOINTS),
    ("joint_vel", g1.NUM_JOINTS),
    ("last_action", g1.NUM_JOINTS),
)
"""Proprioceptive terms of one frame, in observation order (96 values)."""
GIMBAL_TERM = ("gimbal_angle", 1)
"""Appended to the proprioceptive frame in gimbal mode."""
ORACLE_TERMS: tuple[tuple[str, int], ...] = (("ball_pos_h", 3), ("ball_vel_h", 3))
"""The state oracle's perception part: ball position and velocity in the heading frame."""
DEPTH_SLOT = "depth"
"""The camera policies' perception part: one frame per offset."""


def proprio_terms(perception: str) -> tuple[tuple[str, int], ...]:
    """The proprioceptive terms of one frame for a perception mode."""
    return PROPRIO_TERMS + ((GIMBAL_TERM,) if perception == "gimbal" else ())


@dataclass(frozen=True)
class Slot:
    """Where a term sits in the flat actor vector: ``start`` and its (frames × dim) size."""

    start: int
    frames: int
    dim: int

    @property
    def stop(self) -> int:
        return self.start + self.frames * self.dim


def actor_layout(history: int, perception: str = "state", frame_offsets: tuple[int, ...] = (0, 3, 8, 18)
                 ) -> dict[str, Slot]:
    """Offsets of every actor term: history terms term-major (oldest → newest), then perception
    (the oracle's ball state, or ``depth``: one 9 × 16 row-major frame per offset, newest first)."""
    layout, offset = {}, 0
    for name, dim in proprio_terms(perception):
        layout[name] = Slot(offset, history, dim)
        offset += history * dim
    if perception == "state":
        for name, dim in ORACLE_TERMS:
            layout[name] = Slot(offset, 1, dim)
            offset += dim
    elif perception in ("fixed_camera", "gimbal"):
        layout[DEPTH_SLOT] = Slot(offset, len(frame_offsets), FRAME_SIZE)
    elif perception != "none":
        raise ValueError(f"env.perception: unknown mode {perception!r}")
    return layout



# ---------------------------------------------------------------------------- the depth frame

FRAME_W, FRAME_H = 16, 9
FRAME_SIZE = FRAME_W * FRAME_H



def pool_low_percentile(depth: torch.Tensor, factor: int, percentile: float) -> torch.Tensor:
    """(N, 9k, 16k) → (N, 9, 16): the ``percentile`` quantile (near side) of each k × k block.

    The k-th smallest value with k = ceil(percentile · factor²), at least 1: a ball covering that
    many pixels of a block survives pooling; fewer stray pixels do not. Torch tensors, or numpy
    arrays (the deploy node's one frame: the same values, without torch's per-call cost).
    """
    if factor == 1:
        return depth
    n, h, w = depth.shape
    kth = max(1, math.ceil(percentile * factor * factor))
    numpy = isinstance(depth, np.ndarray)
    blocks = (np.transpose if numpy else torch.permute)(
        depth.reshape(n, h // factor, factor, w // factor, factor), (0, 1, 3, 2, 4))
    blocks = blocks.reshape(n, h // factor, w // factor, factor * factor)
    return np.partition(blocks, kth - 1, axis=-1)[..., kth - 1] if numpy else blocks.kthvalue(kth, dim=-1).values


def normalize_depth(depth: torch.Tensor, near: float, far: float) -> torch.Tensor:
    """(clip(d, near, far) − near) / (far − near): ball pixels < 1, empty pixels exactly 1.

    A reading below the near plane is no return (a stereo camera cannot range it): it reads far.
    Torch tensors, or numpy arrays (the same float32 values).
    """
    if isinstance(depth, np.ndarray):
        depth = np.where(depth < near, depth.dtype.type(far), depth)
        return (np.clip(depth, near, far) - depth.dtype.type(near)) / depth.dtype.type(far - near)
    depth = torch.where(depth < near, torch.full_like(depth, far), depth)
    return (depth.clamp(near, far) - near) / (far - near)


# ---------------------------------------------------------------------------- the gimbal's aim

def gimbal_target(torso_pos_w: torch.Tensor, torso_quat_w: torch.Tensor, ball_pos_w: torch.Tensor,
                  active: torch.Tensor, sim_cfg: SimCfg, mount_t: torch.Tensor | None = None) -> torch.Tensor:
    """Oracle aim (N,): gimbal pitch that puts the ball on the optical axis's elevation.

    Elevation of the ball seen from the camera mount in the torso frame, minus the fixed 20° mount
    pitch, clamped to ± gimbal_range; 0 (nominal) where no ball is in flight. ``mount_t``: the
    mount position in the torso frame already on the device (the env passes it, so a captured
    step makes no host copy).
    """
    rot = quat_to_matrix(torso_quat_w)  # (N, 3, 3)
    if mount_t is None:
        mount_t = torso_pos_w.new_tensor(g1.CAMERA_MOUNT_POS)  # a host copy: not inside a CUDA graph
    mount = torso_pos_w + rot @ mount_t
    rel_t = (rot.transpose(-1, -2) @ (ball_pos_w - mount).unsqueeze(-1)).squeeze(-1)
    elevation = torch.atan2(rel_t[:, 2], rel_t[:, 0])
    limit = math.radians(sim_cfg.gimbal_range)
    pitch = (elevation - math.radians(sim_cfg.camera_pitch)).clamp(-limit, limit)
    return torch.where(active, pitch, torch.zeros_like(pitch))


class GimbalTracker:
    """The tracker's aim (``env.gimbal_aim=tracker``): the gimbal pitch command of N gimbals from
    the ball-state estimate of their own camera (``estimator.BallEstimate``: position, velocity,
    validity, world frame), one ``command`` per control step. The one home of the rule: the
    training env (``envs/perception.py``) and the deploy MuJoCo robot (``deploy/mujoco_backend.py``)
    both call it.

    - A valid track whose ball closes on the camera faster than ``min_closing_speed`` and flies
      ``min_height`` above the floor is followed: the target is ``gimbal_target`` of the estimate
      led by ``lead_time`` (within ± gimbal_range).
    - Without one (no track yet, a lost track, a ball on the floor or moving away) the last
      command is held for ``hold_time``, then the target is the nominal pitch 0.
    - The command moves toward its target by at most ``max_rate`` · dt per step.
    - ``reset`` puts worlds at the nominal pitch with no track (an episode's start), and the rule
      brings every gimbal back to nominal between throws, so each throw starts there.

    Torch work on (N, …) tensors only, state updated in place (no host sync: it runs inside a
    captured CUDA step)."""

    def __init__(self, num: int, dt: float, sim_cfg: SimCfg, cfg: TrackerCfg | None = None, device="cpu",
                 dtype=torch.float32, floor_height: float = 0.0):
        self.cfg = cfg or TrackerCfg()
        self.sim_cfg = sim_cfg
        self.dt = dt
        self.floor_height = floor_height
        """The floor's height in the estimate's world frame, m (``EstimatorCfg.floor_height``)."""
        self.pitch = torch.zeros(num, device=device, dtype=dtype)
        """(N,) the last pitch command, rad about the mount (0: nominal)."""
        self.lost_time = torch.full((num,), math.inf, device=device, dtype=dtype)
        """(N,) seconds since a track was last followed (inf: none this episode)."""
        self.following = torch.zeros(num, dtype=torch.bool, device=device)
        """(N,) the last command followed a track."""
        self.mount_t = torch.tensor(g1.CAMERA_MOUNT_POS, device=device, dtype=dtype)
        self._limit = math.radians(sim_cfg.gimbal_range)
        self._step = math.radians(self.cfg.max_rate) * dt

    def reset(self, mask: torch.Tensor | None = None) -> None:
        """Nominal pitch and no track in the worlds of ``mask`` (N,) bool (all where None)."""
        if mask is None:
            mask = torch.ones_like(self.following)
        self.pitch.masked_fill_(mask, 0.0)
        self.lost_time.masked_fill_(mask, math.inf)
        self.following.masked_fill_(mask, False)

    def command(self, torso_pos_w: torch.Tensor, torso_quat_w: torch.Tensor, ball_pos_w: torch.Tensor,
                ball_vel_w: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(N,) this step's pitch command, rad, from the torso's pose (N, 3), (N, 4) and the
        estimate after the last frame: ball position (N, 3), velocity (N, 3), validity (N,)."""
        c = self.cfg
        rot = quat_to_matrix(torso_quat_w)  # (N, 3, 3)
        mount = torso_pos_w + rot @ self.mount_t
        follow = live_track(ball_pos_w, ball_vel_w, valid, mount, c.min_closing_speed, c.min_height,
                            self.floor_height)
        want = gimbal_target(torso_pos_w, torso_quat_w, ball_pos_w + c.lead_time * ball_vel_w, follow,
                             self.sim_cfg, self.mount_t)  # 0 where not followed
        lost = torch.where(follow, torch.zeros_like(self.lost_time), self.lost_time + self.dt)
        held = lost < c.hold_time + 0.5 * self.dt  # whole steps, whatever the float type's round-off
        want = torch.where(~follow & held, self.pitch, want)
        pitch = (self.pitch + (want - self.pitch).clamp(-self._step, self._step)).clamp(-self._limit, self._limit)
        self.pitch.copy_(pitch)
        self.lost_time.copy_(lost)
        self.following.copy_(follow)
        return pitch.clone()


# ---------------------------------------------------------------------------- the exported policy

POLICY_FORMAT = "pacman_rl.policy/1"


def atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def policy_metadata(cfg: Config, layout: dict, obs_dim: int, iterations: int) -> dict:
    """The ``policy.json`` contents for a policy trained with ``cfg`` on an actor ``layout`` for
    ``iterations`` iterations."""
    cam = cfg.env.camera
    return {
        "format": POLICY_FORMAT,
        "iterations": iterations,
        "algorithm": cfg.train.learner,
        "perception": cfg.env.perception,
        "barrier": cfg.env.barrier,
        "ball_source": cfg.env.ball_source,
        "gimbal_aim": cfg.env.gimbal_aim,
        "obs_dim": obs_dim,
        "history": cfg.env.history,
        "layout": {name: {"start": s.start, "frames": s.frames, "dim": s.dim} for name, s in layout.items()},
        "frame_offsets": list(cam.frame_offsets),
        "depth": {"width": 16, "height": 9, "near": cam.near, "far": cam.far, "fovy": cfg.sim.camera_fovy,
                  "pitch": cfg.sim.camera_pitch, "supersample": cam.supersample,
                  "pool_percentile": cam.pool_percentile, "occluders": cam.occluders},
        "joint_names": list(g1.JOINT_NAMES),
        "default_joint_pos": g1.DEFAULT_JOINT_POS.tolist(),
        "action_scale": g1.ACTION_SCALE.tolist(),
        "kp": g1.KP.tolist(),
        "kd": g1.KD.tolist(),
        "effort_limit": g1.EFFORT_LIMIT.tolist(),
        "control_dt": cfg.sim.timestep * cfg.sim.substeps,
        "config": config_to_dict(cfg),
    }


EXPORT_WEIGHTS = "float32"
"""The exported weights' storage type: fp32 throughout, the type the policy runs in, so a plain
``torch.jit.load(path)(obs)`` on float32 observations runs it without this package (the export is
the contract for anyone who loads it). Exports written before this (``policy.json`` ``weights``
``float16``: every network but the observation normaliser in fp16) still load: ``load_policy``
casts them to fp32."""


def export_policy(actor, out_dir: Path, metadata: dict) -> torch.jit.ScriptModule:
    """Write ``out_dir/policy.pt`` (TorchScript of ``actor.as_jit()``, its weights stored as
    ``EXPORT_WEIGHTS``) and ``out_dir/policy.json``; returns the module as written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    module = torch.jit.script(actor.as_jit().to("cpu").eval()).float()
    atomic_write(out_dir / "policy.pt", lambda p: module.save(str(p)))
    meta = {**metadata, "weights": EXPORT_WEIGHTS}
    atomic_write(out_dir / "policy.json", lambda p: p.write_text(json.dumps(meta, indent=1)))
    return module


WALK_PERCEPTION = "none"
"""The perception of a walk policy (``configs/walk.yaml``): proprioception only, no ball."""


def check_export_role(meta: dict, spec, flag: str, alone: str = "") -> None:
    """One-line ``ValueError`` for an export given to the wrong flag: a walk policy (``policy.json``
    ``meta``, perception none) as ``--policy``, or a dodge policy as ``--walk-policy`` (``flag``);
    ``spec``: the path as the user gave it; ``alone``: how the command runs a walk policy alone
    (pacman-eval's walking regime), added to the ``--policy`` line."""
    seen = meta.get("perception")
    if flag == "--walk-policy" and seen not in (None, WALK_PERCEPTION):
        raise ValueError(f"--walk-policy {spec} is a {seen} dodge policy, not a walk policy (an export of "
                         "configs/walk.yaml, perception none): pass it as --policy")
    if flag != "--walk-policy" and seen == WALK_PERCEPTION:
        raise ValueError(f"{flag} {spec} is a walk policy (perception none, no ball in its inputs): pass it as "
                         f"--walk-policy, with a dodge policy as {flag}{alone}")


def trained_with(meta: dict, key: str, default: str) -> str:
    """What the policy of ``policy.json`` ``meta`` was trained with: its ``key`` (``ball_source``,
    ``gimbal_aim``), else its saved config's ``env.<key>`` (exports from before the key), else
    ``default``."""
    return meta.get(key) or ((meta.get("config") or {}).get("env") or {}).get(key) or default


def resolve_export(path: str | Path, what: str) -> Path:
    """The export folder (``policy.pt`` + ``policy.json``) of a policy given as ``policies/<cell>``,
    a run directory, an export folder or a ``policy.pt``; ``what`` names the setting in the error."""
    p = Path(path)
    for candidate in (p, p / "export", p.parent if p.suffix == ".pt" else None):
        if candidate is not None and (candidate / "policy.pt").is_file() and (candidate / "policy.json").is_file():
            return candidate
    raise FileNotFoundError(f"{what}: no exported policy (policy.pt + policy.json) at {path} or in its export/ folder")


def load_policy(path: str | Path) -> tuple[torch.jit.ScriptModule, dict]:
    """Load ``policy.pt`` and the ``policy.json`` beside it (one clear error when either is missing)."""
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    meta_path = path.with_name("policy.json")
    if not path.is_file():
        raise FileNotFoundError(f"policy not found: {path}")
    if not meta_path.is_file() and _training_checkpoint(path):
        export = path.parent / "export"
        raise ValueError(f"{path} is a training checkpoint, not an exported policy: pass its run's export folder"
                         + (f" ({export})" if (export / "policy.json").is_file() else " (RUN/export)"))
    if not meta_path.is_file():
        raise FileNotFoundError(f"policy metadata not found: {meta_path} (exported beside policy.pt)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    if meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"{meta_path}: unknown format {meta.get('format')!r}, expected {POLICY_FORMAT}")
    try:
        module = torch.jit.load(str(path), map_location="cpu").float()  # an older export's fp16 weights: fp32
    except Exception as err:  # noqa: BLE001 - truncated or not a TorchScript archive
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"cannot load policy {path} (truncated or not a TorchScript export?): {first}") from None
    return module, meta


def _training_checkpoint(path: Path) -> bool:
    """A ``torch.save`` archive (a checkpoint or ``resume.pt``) rather than a TorchScript export."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError):
        return False
    return any(n.endswith("/data.pkl") for n in names) and not any("/code/" in n for n in names)


def policy_input_size(module) -> int | None:
    """The input size of an exported actor: its ``input_size`` where it declares one (a conv
    policy, whose normaliser sees only the proprioception), else the size its observation
    normaliser was built for (None: no normaliser)."""
    if isinstance(getattr(module, "input_size", None), int):
        return module.input_size
    mean = getattr(getattr(module, "obs_normalizer", None), "_mean", None)
    return int(mean.shape[-1]) if isinstance(mean, torch.Tensor) else None


def check_policy(module, obs_dim: int, name: str, observation: str) -> None:
    """One-line ``ValueError`` unless ``module`` maps a (1, ``obs_dim``) observation to 29 actions
    (``name``: the policy as the user gave it; ``observation``: what the observation is)."""
    expect = policy_input_size(module)
    if expect is not None and expect != obs_dim:
        raise ValueError(f"policy {name} expects {expect} inputs, the {observation} has {obs_dim}")
    try:
        with torch.no_grad():
            out = module(torch.zeros(1, obs_dim))
    except RuntimeError as err:
        raise ValueError(f"policy {name} does not accept the ({obs_dim},) {observation}: "
                         f"{str(err).strip().splitlines()[0]}") from None
    if out.shape[-1] != g1.NUM_JOINTS:
        raise ValueError(f"policy {name} outputs {out.shape[-1]} actions, the G1 has {g1.NUM_JOINTS}")
