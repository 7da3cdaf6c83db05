"""The checkpoint files of a run directory and how they are read back.

Owns the formats: the full checkpoint ``model_<n>.pt`` (the learner's ``save()`` plus iteration,
config, counters and learning rate) with ``latest.pt`` beside it (a hard link to the newest, a copy
where the file system has no links), the compact ``resume.pt``, which of them a run keeps
(``train.keep_checkpoints``), and reading any of them with one-line errors (a missing, truncated or
foreign file, an export, a folder, a checkpoint of another cell or learner). Every file is written
to a temporary name and renamed. It knows no learner and no environment: the runner hands it the
saved dict and decides when to save.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import warnings
import zipfile
from pathlib import Path

import torch

from pacman_rl.contract import atomic_write

RESUME_FORMAT = "pacman_rl.resume/3"
OLD_RESUME_FORMATS = ("pacman_rl.resume/1", "pacman_rl.resume/2")
"""Earlier compact formats that still load (format 1: every weight in fp16, rsl-rl 5.5; format 2:
the acting network always in the file)."""
ACTING_EXPORT = "export/policy.pt"
"""Where a run's resume file finds the weights of its acting network (format 3): the export
written with it, beside it (``resume.pt`` + ``export/`` travel together, as ``policies/<cell>/``
does); the file keeps only what the export lacks (the action distribution's parameters)."""
RESUME_LIMIT_BYTES = 5 * 2**20
"""A compact resume file stays under this (5 MiB), so every trained cell can live in the repo."""
ACTING_NETWORKS = ("actor_state_dict", "student_state_dict")
"""Kept in fp16: the policy a resumed run acts with. The other networks (critics, the
discriminator) are kept in int8 with a scale per output row; the next updates absorb the
rounding."""
REBUILT = {"target_critic_state_dict": "critic_state_dict"}
"""Left out of a resume file and rebuilt from another entry on load (SAC's target critics start
as copies of the critics)."""
DROPPED = ("teacher_state_dict",)
"""Left out: rebuilt by the run itself (DAgger's teacher is read from its export)."""
CHECKPOINT_NAMES = "latest.pt, model_<n>.pt or resume.pt"
"""What ``--resume`` takes, as the messages name it."""
MODEL_FILE = re.compile(r"model_(\d+)\.pt$")


# ---------------------------------------------------------------------------- the compact resume file


def _is_normaliser(key: str) -> bool:
    return "normalizer" in key or "normalization" in key


def _int8(w: torch.Tensor) -> dict:
    scale = w.abs().amax(dim=-1, keepdim=True).clamp(min=1e-12) / 127.0
    return {"int8": torch.round(w / scale).to(torch.int8), "scale": scale.float()}


def _pack(name: str, value: torch.Tensor, acting: bool):
    """One state-dict entry in a resume file (see ``compact_checkpoint``)."""
    if not value.is_floating_point() or _is_normaliser(name):
        return value
    return value.half() if acting or value.dim() < 2 else _int8(value)


def state_digest(state: dict) -> str:
    """SHA-256 of a state dict's names, dtypes, shapes and bytes (which export a resume file belongs to)."""
    h = hashlib.sha256()
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}:{t.dtype}:{tuple(state[name].shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def compact_checkpoint(saved: dict, export_state: dict | None = None) -> dict:
    """The resume file of a full checkpoint: the acting network in fp16, the other networks'
    matrices in int8 (per-row scales; vectors fp16), observation normalisers and integer buffers
    unchanged, optimiser states and rebuildable networks (``REBUILT``, ``DROPPED``) left out (a
    resumed run restarts Adam at the saved learning rate), the rest (iteration, counters,
    learning rate, config) as is. With ``export_state`` (the state dict of the export written with
    it, ``ACTING_EXPORT``) the acting network's entries that the export holds are left out too, and
    named with the export's digest. Under 5 MiB for every cell config with AMP, either algorithm."""
    out = {"format": RESUME_FORMAT}
    for key, value in saved.items():
        if key.endswith("optimizer_state_dict") or key in REBUILT or key in DROPPED:
            continue
        if key.endswith("_state_dict"):
            acting = key in ACTING_NETWORKS
            if acting and export_state is not None:
                shared = sorted(k for k, v in value.items() if k in export_state and export_state[k].shape == v.shape)
                out["acting_export"] = {"network": key, "file": ACTING_EXPORT, "entries": shared,
                                        "digest": state_digest({k: export_state[k] for k in shared})}
                value = {k: v for k, v in value.items() if k not in shared}
            value = {k: _pack(k, v, acting) for k, v in value.items()}
        out[key] = value
    return out


def expand_checkpoint(compact: dict, path: str | Path | None = None) -> dict:
    """The inverse of ``compact_checkpoint`` up to rounding: fp32 weights, rebuilt networks, and
    (format 3) the acting network's weights read from the export beside ``path``."""
    def unpack(v):
        if isinstance(v, dict):
            return v["int8"].float() * v["scale"]
        return v.float() if v.dtype == torch.float16 else v
    ref = compact.get("acting_export")
    out = {key: ({k: unpack(v) for k, v in value.items()} if key.endswith("_state_dict") else value)
           for key, value in compact.items() if key not in ("format", "acting_export")}
    if ref is not None:
        out[ref["network"]].update(_acting_from_export(ref, Path(path or ".")))
    for key, source in REBUILT.items():
        if source in out and "log_alpha" in out:  # an off-policy checkpoint: its critics have targets
            out[key] = {k: v.clone() for k, v in out[source].items()}
    return out


def _acting_from_export(ref: dict, path: Path) -> dict:
    """The acting network's entries of a format-3 resume file at ``path``, from its export."""
    export = path.parent / ref["file"]
    if not export.is_file():
        raise FileNotFoundError(f"{path}: its policy's weights are in {export}, written with it, which is missing "
                                "(keep resume.pt and export/ together, or resume from latest.pt)")
    state = torch.jit.load(str(export), map_location="cpu").state_dict()
    shared = {k: state[k] for k in ref["entries"] if k in state}
    if len(shared) != len(ref["entries"]) or state_digest(shared) != ref["digest"]:
        raise ValueError(f"{path}: {export} is not the export written with it (a later or earlier checkpoint's): "
                         "resume from latest.pt, or publish resume.pt and export/ of one checkpoint together")
    return {k: v.float() if v.is_floating_point() else v for k, v in shared.items()}


# ---------------------------------------------------------------------------- writing and keeping


def write_checkpoint(saved: dict, path: Path, export_state: dict | None = None) -> None:
    """``path`` (``model_<n>.pt``), ``latest.pt`` (the same file) and ``resume.pt`` beside it
    (taking its acting network from the export of ``export_state``, already written)."""
    atomic_write(path, lambda p: torch.save(saved, p))
    atomic_write(path.with_name("latest.pt"), lambda p: _link_or_copy(path, p))
    atomic_write(path.with_name("resume.pt"), lambda p: torch.save(compact_checkpoint(saved, export_state), p))


def _link_or_copy(source: Path, target: Path) -> None:
    target.unlink(missing_ok=True)
    try:
        os.link(source, target)  # no second copy on disk
    except OSError:
        shutil.copyfile(source, target)


def model_files(run_dir: Path) -> list[Path]:
    """The ``model_<n>.pt`` files of a run directory, oldest written first."""
    found = [p for p in Path(run_dir).glob("model_*.pt") if MODEL_FILE.fullmatch(p.name)]
    return sorted(found, key=lambda p: (p.stat().st_mtime, int(MODEL_FILE.fullmatch(p.name).group(1))))


def prune_checkpoints(run_dir: Path, keep: int, current: Path) -> list[Path]:
    """Delete all but the newest ``keep`` ``model_<n>.pt`` files (by when they were written, so a
    run resumed from an earlier checkpoint keeps what it writes now) and their ``export/model_<n>/``
    folders; ``current`` always stays; ``keep`` 0 keeps every one. Returns what was deleted."""
    files = model_files(run_dir)
    if keep <= 0 or len(files) <= keep:
        return []
    old = [p for p in files if p != current][: len(files) - keep]
    for path in old:
        path.unlink(missing_ok=True)
        shutil.rmtree(Path(run_dir) / "export" / path.stem, ignore_errors=True)
    return old


def checkpoint_bytes(model_path: Path) -> tuple[int, int]:
    """Bytes on disk of one kept checkpoint (``model_<n>.pt`` and ``export/model_<n>/``), and of
    what a run holds once whatever it keeps (``resume.pt``, the latest export; ``latest.pt`` is a
    link)."""
    run = model_path.parent

    def size(paths) -> int:
        return sum(p.stat().st_size for p in paths if p.is_file())

    one = model_path.stat().st_size + size((run / "export" / model_path.stem).glob("*"))
    return one, size([run / "resume.pt", *(run / "export").glob("policy.*")])


# ---------------------------------------------------------------------------- reading


def resolve_resume(path: str | Path) -> Path:
    """The checkpoint file ``--resume`` names: a file as given, or a run directory's ``latest.pt``
    (else its ``resume.pt``); one-line errors for an export, a folder without a checkpoint or a
    missing path."""
    p = Path(path)
    if p.is_file():
        return p
    if p.is_dir():
        for name in ("latest.pt", "resume.pt"):
            if (p / name).is_file():
                return p / name
        if (p / "policy.json").is_file():
            run = p.parent if p.name == "export" else p.parent.parent
            there = [run / n for n in ("latest.pt", "resume.pt") if (run / n).is_file()]
            hint = f"resume {there[0]}" if there else f"resume from its run directory's {CHECKPOINT_NAMES}"
            raise ValueError(f"{p} is an exported policy (policy.pt + policy.json), not a training checkpoint: "
                             f"{hint}")
        raise FileNotFoundError(f"no checkpoint in {p}: --resume takes a run directory or its {CHECKPOINT_NAMES}")
    raise FileNotFoundError(f"checkpoint not found: {p}")


def _torchscript(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as zf:
            return any("/code/" in n or n.endswith("/constants.pkl") for n in zf.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def read_checkpoint(path: str | Path, map_location: str | None = "cpu") -> dict:
    """A full checkpoint, or a compact resume file expanded to one (with ``"compact": True``);
    a one-line ``ValueError`` for a file that is not a checkpoint of this project."""
    path = Path(path)
    if _torchscript(path):
        raise ValueError(f"{path} is an exported policy (TorchScript), not a training checkpoint: resume from a run "
                         f"directory's {CHECKPOINT_NAMES}")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*looks like a TorchScript archive")
            loaded = torch.load(path, weights_only=False, map_location=map_location)
    except Exception as err:  # noqa: BLE001 - truncated, not a torch file, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ValueError(f"cannot read checkpoint {path} ({path.stat().st_size:,} bytes): truncated or not a "
                         f"checkpoint ({type(err).__name__}: {first})") from None
    if not isinstance(loaded, dict) or "iter" not in loaded:
        raise ValueError(f"{path} is not a training checkpoint (an exported policy?): resume from a run "
                         f"directory's {CHECKPOINT_NAMES}")
    fmt = loaded.get("format")
    if fmt is not None and fmt != RESUME_FORMAT and fmt not in OLD_RESUME_FORMATS:
        raise ValueError(f"{path}: unknown resume format {fmt!r} (this version reads {RESUME_FORMAT})")
    if fmt is not None:
        loaded = expand_checkpoint(loaded, path)
        loaded["compact"] = True
    return loaded


def saved_learner(saved_cfg: dict) -> str:
    """The learner a checkpoint's config trained with (configs of every format so far)."""
    train = saved_cfg.get("train", {}) or {}
    if (train.get("distill", {}) or {}).get("teacher") or train.get("teacher"):
        return "dagger"
    return train.get("algorithm", "ppo")


def check_same_cell(path, loaded: dict, cfg) -> None:
    """One line when a checkpoint was trained for another task, cell or learner than ``cfg``."""
    saved_cfg = loaded.get("pacman_config", {}) or {}
    env_saved = saved_cfg.get("env", {}) or {}
    here = {"task": cfg.env.task, "perception": cfg.env.perception, "barrier": cfg.env.barrier,
            "learner": cfg.train.learner}
    there = {"task": env_saved.get("task", "dodge"), "perception": env_saved.get("perception"),
             "barrier": env_saved.get("barrier"), "learner": saved_learner(saved_cfg)}
    for key in here:
        if there[key] is not None and there[key] != here[key]:
            raise ValueError(f"checkpoint {path} was trained with {key} {there[key]!r}, this config has "
                             f"{here[key]!r}: resume it with the config it was trained with (leave out --config "
                             "to take the run's own)")


# ---------------------------------------------------------------------------- a warm start


def warm_start_actor(actor: torch.nn.Module, export: str | Path, layout: dict,
                     held: dict[str, torch.Tensor] | None = None) -> int:
    """Load an export's normaliser and MLP into a new run's ``actor`` (an rsl-rl ``MLPModel`` over
    the actor ``layout``), matching inputs by term: each term of ``layout`` that the export's
    layout has with the same size takes its columns of the first layer and its normaliser
    statistics; the others keep zero weight and a unit normaliser. The export's terms that
    ``layout`` lacks are held at ``held[term]`` (raw observation values; else at the normaliser's
    mean): their part of the first layer is folded into its bias, so the new actor acts as the
    export would with those inputs fixed. Every other weight must have the same shape. Returns how
    many inputs came from the export."""
    from pacman_rl.contract import load_policy, resolve_export

    path = resolve_export(export, "train.init_actor")
    module, meta = load_policy(path)
    theirs = {k: v.float() for k, v in module.state_dict().items()}
    mine = actor.state_dict()
    first = "mlp.0.weight"
    if first not in theirs or first not in mine:
        raise ValueError(f"train.init_actor {path}: only an MLP actor warm-starts an MLP actor (no {first})")
    their_layout = meta.get("layout", {})
    ours, cols = [], []
    for term, slot in layout.items():
        t = their_layout.get(term)
        if t is not None and t["frames"] * t["dim"] == slot.frames * slot.dim:
            ours += range(slot.start, slot.stop)
            cols += range(t["start"], t["start"] + t["frames"] * t["dim"])
    if not ours:
        raise ValueError(f"train.init_actor {path}: its inputs share no term with this run's "
                         f"({', '.join(layout)})")
    ours_t, cols_t = torch.tensor(ours), torch.tensor(cols)
    bias = theirs["mlp.0.bias"].clone()
    for term, t in their_layout.items():
        if term in layout or term not in (held or {}):
            continue  # a missing term without a held value sits at its mean: a zero normalised input
        cut = slice(t["start"], t["start"] + t["frames"] * t["dim"])
        x = torch.as_tensor(held[term], dtype=torch.float32).reshape(-1).repeat(t["frames"])
        z = (x - theirs["obs_normalizer._mean"][0, cut]) / theirs["obs_normalizer._std"][0, cut]
        bias += theirs[first][:, cut] @ z
    theirs["mlp.0.bias"] = bias
    new = {}
    for key, value in mine.items():
        if key not in theirs:
            continue  # the action distribution's parameters: afresh
        w = theirs[key].to(value.device)
        if key == first:
            w_new = torch.zeros_like(value)
            w_new[:, ours_t] = w[:, cols_t].to(value.dtype)
        elif key.startswith("obs_normalizer.") and value.dim() == 2:
            w_new = value.clone()
            w_new[:, ours_t] = w[:, cols_t].to(value.dtype)
        elif w.shape != value.shape:
            raise ValueError(f"train.init_actor {path}: actor {key} has shape {tuple(w.shape)} there, "
                             f"{tuple(value.shape)} here (train.actor_hidden_dims must match)")
        else:
            w_new = w.to(value.dtype)
        new[key] = w_new
    actor.load_state_dict(new, strict=False)
    return len(ours)
