"""Rewrite a published cell (``policies/<cell>/``) or a published export folder in the current formats.

The export's weights are stored as ``contract.EXPORT_WEIGHTS`` (fp32; an export written with fp16
weights, the format before, is upcast: the policy's numbers, so its behaviour, stay exactly as they
were), and a cell's ``resume.pt`` is rewritten in ``checkpoint.RESUME_FORMAT``, which takes the
policy's weights from that export instead of holding a second copy: a file already in that format
keeps everything but the digest that names its export; an older one (format 2, the policy in fp16
in the file) is compacted anew, losing nothing (its fp16 policy and the export are the same
numbers; evaluate the cell again afterwards all the same). Every file is written to a temporary
name and renamed; the resume file is read back against the export just written, and must give
the very numbers it gave before.

    python scripts/compact_cell.py policies/link_cbf_state [results/walk_cpu/export ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from pacman_rl.contract import EXPORT_WEIGHTS, atomic_write, resolve_export
from pacman_rl.rl import checkpoint as ckpt

WEIGHTS = getattr(torch, EXPORT_WEIGHTS)


def _same(a: dict, b: dict) -> bool:
    """Two (expanded) checkpoints hold the same entries with the same values."""
    if a.keys() != b.keys():
        return False
    for key, value in a.items():
        if isinstance(value, dict):
            if not _same(value, b[key]):
                return False
        elif torch.is_tensor(value):
            if not (torch.is_tensor(b[key]) and value.dtype == b[key].dtype and torch.equal(value, b[key])):
                return False
        elif value != b[key] and not (value != value and b[key] != b[key]):  # NaN equals NaN here
            return False
    return True


def compact_cell(where: Path) -> tuple[int, int]:
    """Rewrite the export of ``where`` (a cell folder, or an export folder) and the ``resume.pt``
    of its cell, where it has one; returns their bytes before and after."""
    folder = resolve_export(where, "compact_cell")
    export, meta_path = folder / "policy.pt", folder / "policy.json"
    resume = folder.parent / "resume.pt" if folder.name == "export" else None
    resume = resume if resume is not None and resume.is_file() else None
    files = [export, meta_path] + ([resume] if resume is not None else [])
    before = sum(p.stat().st_size for p in files)
    saved = raw = None
    if resume is not None:
        raw = torch.load(resume, weights_only=False, map_location="cpu")
        saved = ckpt.read_checkpoint(resume)  # expanded (format 3: its policy from the export as it is now)
        saved.pop("compact", None)
    module = torch.jit.load(str(export), map_location="cpu")
    old = {k: v.clone() for k, v in module.state_dict().items()}
    module.to(WEIGHTS)
    state = module.state_dict()
    for name, value in old.items():
        if value.is_floating_point() and not torch.equal(value.to(WEIGHTS), state[name]):
            raise SystemExit(f"error: {export}: {name} does not convert to {EXPORT_WEIGHTS} exactly")
    if saved is not None:
        acting = next(k for k in ckpt.ACTING_NETWORKS if k in saved)
        for name, value in saved[acting].items():  # the export and the resume file of one checkpoint?
            if name in state and not torch.equal(value.to(state[name].dtype), state[name]):
                raise SystemExit(f"error: {where}: {export} and {resume} are of different checkpoints ({acting} "
                                 f"{name} differs); publish the pair of one checkpoint")
    atomic_write(export, lambda p: module.save(str(p)))
    meta = json.loads(meta_path.read_text())
    meta["weights"] = EXPORT_WEIGHTS
    atomic_write(meta_path, lambda p: p.write_text(json.dumps(meta, indent=1)))
    if resume is not None:
        if raw.get("format") == ckpt.RESUME_FORMAT:  # only the digest of the export it names changes
            ref = raw["acting_export"]
            ref["digest"] = ckpt.state_digest({k: state[k] for k in ref["entries"]})
            new = raw
        else:
            new = ckpt.compact_checkpoint(saved, state)
        atomic_write(resume, lambda p: torch.save(new, p))
        again = ckpt.read_checkpoint(resume)  # reads back against the export just written ...
        again.pop("compact", None)
        if raw.get("format") == ckpt.RESUME_FORMAT and not _same(again, saved):  # ... to the same numbers
            raise SystemExit(f"error: {resume}: reads back to other values than before")
    return before, sum(p.stat().st_size for p in files)


def main(argv: list[str]) -> None:
    if not argv:
        raise SystemExit(__doc__.strip().splitlines()[-1].strip())
    for arg in argv:
        b, a = compact_cell(Path(arg))
        print(f"{arg}: export{' + resume.pt' if (Path(arg) / 'resume.pt').is_file() else ''} "
              f"{b / 1e6:.2f} -> {a / 1e6:.2f} MB")


if __name__ == "__main__":
    from pacman_rl.cli import run_script

    run_script(lambda: main(sys.argv[1:]))
