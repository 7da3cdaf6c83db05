"""The run's record of itself: ``config.yaml`` in the run directory.

Owns that file — the complete resolved config of the run's latest invocation (every field, so
``--config RUN/config.yaml`` starts a new run just like it), headed by comments that say how the
run was started (the config file and every ``--set``), what ``pacman-train`` chose itself (CPU
sizes) and each later invocation with what it changed — and reading it back, the one-line account
of what an invocation changes against it, whether a folder holds a run, and the resume command a
stopped run prints. Light on purpose (PyYAML and the config module, no torch): ``pacman-train``
checks a config and its overrides against it before it imports the learners.
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path

import yaml

from pacman_rl.config import ConfigError, config_to_dict, load_config, resolve_config_path

RECORD_NAME = "config.yaml"


def record_beside(checkpoint: str | Path) -> Path | None:
    """The run record of the run directory a checkpoint (or the directory itself) belongs to."""
    p = Path(checkpoint)
    path = (p if p.is_dir() else p.parent) / RECORD_NAME
    return path if path.is_file() else None


def holds_run(run_dir: Path) -> bool:
    """A folder written by ``pacman-train``: a record, a checkpoint or a tensorboard log."""
    run_dir = Path(run_dir)
    return run_dir.is_dir() and ((run_dir / RECORD_NAME).is_file() or any(run_dir.glob("*.pt"))
                                 or any(run_dir.glob("events.out.tfevents*")))


def program() -> str:
    """How the user runs ``pacman-train`` (the console script, or ``python -m pacman_rl train``)."""
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path()
    return "python -m pacman_rl train" if argv0.parts[-2:] == ("pacman_rl", "__main__.py") else "pacman-train"


def command(args: list[str]) -> str:
    """A shell command line of ``pacman-train`` with ``args``, quoted so that it pastes."""
    return " ".join([program(), *(shlex.quote(str(a)) for a in args)])


def resume_command(checkpoint: Path) -> str:
    """The command that continues the run of ``checkpoint`` as it was (its record says the rest)."""
    return command(["--resume", str(checkpoint)])


def invocation_args(config: str | None, overrides: list[str], resume: str | None, run_dir: str | None) -> list[str]:
    args = []
    if config is not None:
        args += ["--config", config]
    if run_dir is not None:
        args += ["--run-dir", run_dir]
    if resume is not None:
        args += ["--resume", resume]
    if overrides:
        args += ["--set", *overrides]
    return args


def flatten(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _shown(value) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_shown(v) for v in value) + "]"
    return str(value)


def config_changes(before: dict, after: dict) -> list[str]:
    """``key old → new`` for every field of both config dicts whose value differs (a field that
    only one has, such as one added since an old checkpoint was written, is no change)."""
    a, b = flatten(before), flatten(after)
    norm = lambda v: list(v) if isinstance(v, tuple) else v  # noqa: E731
    return [f"{k} {_shown(a[k])} → {_shown(b[k])}" for k in sorted(a.keys() & b.keys()) if norm(a[k]) != norm(b[k])]


class _Dumper(yaml.SafeDumper):
    """Sections as blocks, lists on one line."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


def source_of(config: str) -> str:
    """The config file a run starts from, as an absolute path."""
    return str(resolve_config_path(config).resolve())


def write_record(run_dir: Path, cfg, args: list[str], chosen: list[str], changes: list[str],
                 source: str | None) -> Path:
    """Write ``RUN/config.yaml`` for the invocation ``args`` (a new run when no record is there,
    else one more invocation in its header); ``source``: the config file the run started from."""
    path = Path(run_dir) / RECORD_NAME
    history, started = [], [f"# Started from {source}"] if source else []
    if path.is_file():
        lines = path.read_text().splitlines()
        history = [line for line in lines if line.startswith("#   ")]
        started = [line for line in lines if line.startswith("# Started from ")] or started
    when = time.strftime("%Y-%m-%d %H:%M:%S")
    entry = f"#   {when}: {command(args)}"
    if chosen:
        entry += f"  [chosen by pacman-train: {' '.join(chosen)}]"
    if changes:
        entry += f"  [changed: {'; '.join(changes)}]"
    header = ["# The resolved config of this run, every field (written by pacman-train at each start).",
              f"# Continue the run: {resume_command(Path(run_dir) / 'latest.pt')}",
              f"# A new run like it: {program()} --config {shlex.quote(str(path))}"]
    header += [*started, "# Invocations:"]
    body = yaml.dump(config_to_dict(cfg), Dumper=_Dumper, sort_keys=False, width=120)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join([*header, *history, entry, ""]) + body)
    tmp.replace(path)
    return path


def check_quickly(config: str | None, overrides: list[str], resume: str | None) -> None:
    """The checks that need no torch, before ``pacman-train`` imports the learners: the config
    and every override (or, resuming without ``--config``, the overrides against the run's
    record), that there is something to start from, and that a ``--resume`` path exists. One-line
    ``ConfigError`` (``FileNotFoundError`` for the missing checkpoint) otherwise."""
    if config is None and resume is None:
        raise ConfigError("pacman-train needs --config (a new run) or --resume RUN/latest.pt (continue a run, "
                          "its config taken from the run)")
    if resume is not None and not Path(resume).exists():  # checkpoint.resolve_resume's line, before torch
        raise FileNotFoundError(f"checkpoint not found: {resume}")
    if config is not None:
        load_config(config, overrides)
    elif (record := record_beside(resume)) is not None:
        load_config(record, overrides)
