"""Rewrite a published cell (``policies/<cell>/``) in the current compact format.

The export's weights go to fp16 (``contract.EXPORT_WEIGHTS``; the observation normaliser stays
fp32) and ``resume.pt`` is rewritten in ``checkpoint.RESUME_FORMAT``, which takes the policy's
weights from that export instead of holding a second copy. A cell published before these formats
(fp32 export, format-2 resume file with the policy in fp16) loses nothing: its resume file's fp16
policy and the fp16 export are the same numbers. Evaluate the cell again afterwards.

    python scripts/compact_cell.py policies/link_cbf_state [policies/... ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from pacman_rl.contract import EXPORT_WEIGHTS, atomic_write
from pacman_rl.rl import checkpoint as ckpt


def compact_cell(cell: Path) -> tuple[int, int]:
    """Rewrite ``cell``'s export and resume file; returns their bytes before and after."""
    export, meta_path, resume = cell / "export" / "policy.pt", cell / "export" / "policy.json", cell / "resume.pt"
    for path in (export, meta_path, resume):
        if not path.is_file():
            raise SystemExit(f"error: {path} not found (a published cell has resume.pt and export/)")
    before = export.stat().st_size + resume.stat().st_size
    saved = ckpt.read_checkpoint(resume)  # the old format, expanded (the acting network from the file)
    saved.pop("compact", None)
    module = torch.jit.load(str(export), map_location="cpu")
    for name, child in module.named_children():
        if "normalizer" not in name:
            child.half()
    acting = next(k for k in ckpt.ACTING_NETWORKS if k in saved)
    state = module.state_dict()
    for name, value in saved[acting].items():  # the export and the resume file of one checkpoint?
        if name in state and not torch.equal(value.to(state[name].dtype), state[name]):
            raise SystemExit(f"error: {cell}: {export} and {resume} are of different checkpoints ({acting} {name} "
                             "differs); publish the pair of one checkpoint")
    atomic_write(export, lambda p: module.save(str(p)))
    meta = json.loads(meta_path.read_text())
    meta["weights"] = EXPORT_WEIGHTS
    atomic_write(meta_path, lambda p: p.write_text(json.dumps(meta, indent=1)))
    atomic_write(resume, lambda p: torch.save(ckpt.compact_checkpoint(saved, module.state_dict()), p))
    ckpt.read_checkpoint(resume)  # reads back against the export just written
    return before, export.stat().st_size + resume.stat().st_size


if __name__ == "__main__":
    if len(sys.argv) < 2:
        raise SystemExit(__doc__.strip().splitlines()[-1].strip())
    for arg in sys.argv[1:]:
        b, a = compact_cell(Path(arg))
        print(f"{arg}: export + resume.pt {b / 1e6:.2f} -> {a / 1e6:.2f} MB")
