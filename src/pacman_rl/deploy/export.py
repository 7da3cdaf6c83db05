"""Policy export: a TorchScript module (actor observation → actions, normaliser included) plus
``policy.json`` with everything a deploy loop needs to build that observation and apply the action.

No ONNX. Files are written to a temporary name and renamed, so a reader never sees half a policy.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from pacman_rl.config import Config, config_to_dict
from pacman_rl.robot import g1

POLICY_FORMAT = "pacman_rl.policy/1"


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def policy_metadata(cfg: Config, layout: dict, obs_dim: int, iteration: int) -> dict:
    """The ``policy.json`` contents for a policy trained with ``cfg`` on an actor ``layout``."""
    cam = cfg.env.camera
    return {
        "format": POLICY_FORMAT,
        "iteration": iteration,
        "perception": cfg.env.perception,
        "barrier": cfg.env.barrier,
        "obs_dim": obs_dim,
        "history": cfg.env.history,
        "layout": {name: {"start": s.start, "frames": s.frames, "dim": s.dim} for name, s in layout.items()},
        "frame_offsets": list(cam.frame_offsets),
        "depth": {"width": 16, "height": 9, "near": cam.near, "far": cam.far, "fovy": cfg.sim.camera_fovy,
                  "pitch": cfg.sim.camera_pitch, "supersample": cam.supersample,
                  "pool_percentile": cam.pool_percentile},
        "joint_names": list(g1.JOINT_NAMES),
        "default_joint_pos": g1.DEFAULT_JOINT_POS.tolist(),
        "action_scale": g1.ACTION_SCALE.tolist(),
        "kp": g1.KP.tolist(),
        "kd": g1.KD.tolist(),
        "effort_limit": g1.EFFORT_LIMIT.tolist(),
        "control_dt": cfg.sim.timestep * cfg.sim.substeps,
        "config": config_to_dict(cfg),
    }


def export_policy(actor, out_dir: Path, metadata: dict) -> Path:
    """Write ``out_dir/policy.pt`` (TorchScript of ``actor.as_jit()``) and ``out_dir/policy.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    module = torch.jit.script(actor.as_jit().to("cpu").eval())
    _atomic_write(out_dir / "policy.pt", lambda p: module.save(str(p)))
    _atomic_write(out_dir / "policy.json", lambda p: p.write_text(json.dumps(metadata, indent=1)))
    return out_dir / "policy.pt"


def load_policy(path: str | Path) -> tuple[torch.jit.ScriptModule, dict]:
    """Load ``policy.pt`` and the ``policy.json`` beside it (one clear error when either is missing)."""
    path = Path(path)
    if path.is_dir():
        path = path / "policy.pt"
    meta_path = path.with_name("policy.json")
    if not path.is_file():
        raise FileNotFoundError(f"policy not found: {path}")
    if not meta_path.is_file():
        raise FileNotFoundError(f"policy metadata not found: {meta_path} (exported beside policy.pt)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{meta_path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    if meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"{meta_path}: unknown format {meta.get('format')!r}, expected {POLICY_FORMAT}")
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as err:  # noqa: BLE001 - truncated or not a TorchScript archive
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"cannot load policy {path} (truncated or not a TorchScript export?): {first}") from None
    return module, meta
