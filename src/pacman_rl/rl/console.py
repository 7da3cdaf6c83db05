"""What training shows a user while it runs: learning curves, the console line, progress, the ETA.

Owns the per-iteration learning-curve values (``CURVE_RATES``) and their ``curve.csv`` rows, the
console line of an iteration (fitted to the terminal's width by dropping its least important
parts first), the background progress lines inside a long phase (building the environment, a
long collection or update), and the ETA: per phase of the learner (SAC's warm-up, then learning),
from the median of that phase's recent iterations. It prints and appends to files; it decides
nothing about training.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import shutil
import statistics
import sys
import threading
import time
from collections import deque
from pathlib import Path

import torch

from pacman_rl.envs.dodge import CURVE_COUNTS

# ---------------------------------------------------------------------------- learning curves

CURVE_RATES = {
    "dodge/success_rate": ("curve/survived", "curve/resolved"),
    "dodge/throw_hit_rate": ("curve/hits", "curve/resolved"),
    "dodge/throw_fall_rate": ("curve/falls", "curve/resolved"),
    "barrier/clearance_during_throws": ("curve/clearance_sum", "curve/throw_steps"),
    "barrier/link_cbf_during_throws": ("curve/barrier_sum", "curve/throw_steps"),
    "walking/tracking_error_vx": ("curve/walk_vx_err", "curve/walk_steps"),
    "walking/tracking_error_vy": ("curve/walk_vy_err", "curve/walk_steps"),
    "walking/tracking_error_wz": ("curve/walk_wz_err", "curve/walk_steps"),
}
"""Per-iteration learning-curve values: ratio of two per-step sums the env logs (``CURVE_COUNTS``)
over the iteration. Over the throws resolved in the iteration (hit, fall, or survived the trial
window): the dodge success, hit and fall rates; over the steps with a live ball: the mean minimum
link clearance (m) and the mean Link-CBF value; over the walking worlds' steps outside their trials
(``env.walking``, else NaN): the mean absolute command-tracking error of vx, vy (m/s) and ωz (rad/s)."""
CURVE_FIELDS = ("iteration", "env_steps", "train_seconds", "wall_seconds", "throws_resolved",
                *(k.split("/")[1] for k in CURVE_RATES), "mean_reward", "mean_episode_length", "style_share",
                "behavior_loss", "collect_seconds", "learn_seconds")
"""Columns of ``curve.csv`` (one row per iteration, appended across resumes; ``iteration`` is
the count of completed iterations; ``behavior_loss``: DAgger's imitation loss, else empty)."""


def learning_curve_values(ep_extras: list[dict]) -> dict[str, float]:
    """Turn the env's per-step ``curve/*`` sums of one iteration into ``CURVE_RATES`` (NaN where the
    iteration resolved no throw) and ``dodge/throws_resolved``; removes the raw sums from
    ``ep_extras`` so they are not logged as per-step means."""
    if not ep_extras or CURVE_COUNTS[0] not in ep_extras[0]:
        return {}
    stacked = torch.stack([torch.stack([torch.as_tensor(e.pop(k), dtype=torch.float32) for k in CURVE_COUNTS])
                           for e in ep_extras])
    total = dict(zip(CURVE_COUNTS, stacked.sum(0).cpu().tolist()))
    out = {"dodge/throws_resolved": total["curve/resolved"]}
    for key, (num, den) in CURVE_RATES.items():
        out[key] = total[num] / total[den] if total[den] > 0 else math.nan
    return out


def append_curve_row(path: Path, row: dict) -> None:
    """Append ``row`` to ``curve.csv``; a file with older columns is first rewritten with these
    (its rows keep their values, new columns empty)."""
    if path.is_file():
        fields, rows = _read_curve(path)
        if tuple(fields) != CURVE_FIELDS:
            _rewrite_curve(path, CURVE_FIELDS, rows)
    new = not path.is_file()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
        if new:
            writer.writeheader()
        writer.writerow({k: _significant(v) for k, v in row.items()})


def drop_curve_rows_after(path: Path, iteration: int) -> int:
    """Remove the rows of ``curve.csv`` past ``iteration`` (a run resumed from an earlier checkpoint
    of its own directory, e.g. after a crash: those iterations were not saved and are done again);
    returns how many were removed (the file rewritten through a temporary name)."""
    if not path.is_file():
        return 0
    fields, rows = _read_curve(path)
    kept = [r for r in rows if not (r.get("iteration") or "").isdigit() or int(r["iteration"]) <= iteration]
    if len(kept) < len(rows):
        _rewrite_curve(path, fields or CURVE_FIELDS, kept)
    return len(rows) - len(kept)


def _read_curve(path: Path) -> tuple[list[str], list[dict]]:
    """The header and the rows of a ``curve.csv``."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames or ()), list(reader)


def _rewrite_curve(path: Path, fields, rows: list[dict]) -> None:
    """Write ``curve.csv`` anew with ``fields`` (columns a row lacks left empty, others dropped),
    through a temporary name."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as g:
        writer = csv.DictWriter(g, fieldnames=list(fields), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(path)


def _significant(value, digits: int = 6):
    """A float of a ``curve.csv`` row to ``digits`` significant digits (a published cell's curve
    stays small); other values as they are."""
    return float(f"{value:.{digits}g}") if isinstance(value, float) and math.isfinite(value) else value


# ---------------------------------------------------------------------------- small formats


def quiet_stdout(verbose: bool):
    """A context that swallows library prints on stdout unless ``verbose``."""
    return contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())


def duration(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    h, rest = divmod(seconds, 3600)
    return f"{h}:{rest // 60:02d}:{rest % 60:02d}" if h else f"{rest // 60}:{rest % 60:02d}"


def pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{100 * x:.0f}%"


def terminal_width() -> int:
    """Columns of the terminal (``COLUMNS`` where set). Output to a file or pipe (a log, a GPU job's
    train.log) is not wrapped by anything: there the whole line is kept."""
    if "COLUMNS" not in os.environ and not sys.stdout.isatty():
        return 10_000
    return shutil.get_terminal_size((80, 24)).columns


def fit_line(parts: list[list[tuple[float, str]]], width: int) -> str:
    """Join parts with two spaces within ``width`` columns. A part is its forms from the fullest to
    the shortest ("" drops it), each with the priority of giving it up for the next; while the line
    is too wide, the part whose current form has the lowest priority takes its next form."""
    chosen = [0] * len(parts)

    def line() -> str:
        return "  ".join(part[i][1] for part, i in zip(parts, chosen) if part[i][1])

    while len(line()) > width:
        shrinkable = [k for k, part in enumerate(parts) if chosen[k] < len(part) - 1]
        if not shrinkable:
            break
        k = min(shrinkable, key=lambda k: (parts[k][chosen[k]][0], -k))
        chosen[k] += 1
    return line()


# ---------------------------------------------------------------------------- ETA


class IterationClock:
    """Recent iteration times per phase (``warm-up``, ``learning``, …) and the ETA they give: the
    median of the last ``window`` iterations of each phase (not the last one alone, which a
    checkpoint or a slow first update skews)."""

    def __init__(self, window: int = 10):
        self.times: dict[str, deque] = {}
        self.window = window

    def add(self, phase: str, seconds: float) -> None:
        self.times.setdefault(phase, deque(maxlen=self.window)).append(seconds)

    def typical(self, phase: str) -> float | None:
        """Median seconds of the phase's recent iterations (None: none yet)."""
        times = self.times.get(phase)
        return statistics.median(times) if times else None

    def eta(self, left: dict[str, int]) -> float | None:
        """Seconds for ``left`` iterations per phase; None where a phase with iterations left has
        no timing yet."""
        total = 0.0
        for phase, n in left.items():
            if n <= 0:
                continue
            t = self.typical(phase)
            if t is None:
                return None
            total += n * t
        return total


def iteration_line(row: dict, iteration_s: float, steps: int, target: int, clock: IterationClock, warm_left: int,
                   deadline: float | None, phase: str = "learning", stats: dict | None = None,
                   width: int | None = None) -> str:
    """One line within the terminal's width: iteration n/total, env steps/s (``steps`` env steps
    in ``iteration_s``), collection and learning seconds, mean return, the dodge rates over the
    throws the iteration resolved, the style share (DAgger: the imitation loss and the teacher's
    share), and the ETA (``clock``'s recent iterations, phase by phase, ``warm_left`` of them
    warm-up) to ``max_minutes`` (``deadline``, monotonic seconds) or ``max_iterations``
    (``target``), whichever comes first. The least important parts go first where the width is
    short."""
    stats = stats or {}
    n = row["iteration"]
    left_it = clock.eta({"warm-up": warm_left, "learning": target - n - warm_left})
    until = "max_iterations"
    if deadline is not None and (left_it is None or deadline - time.monotonic() < left_it):
        left_it, until = deadline - time.monotonic(), "max_minutes"
    # each part: its forms, fullest first, with the priority of giving one up (a single form stays)
    parts = [[(0, f"iteration {n}/{target}")], [(0, "SAC warm-up" if phase == "warm-up" else "")],
             [(0, f"{steps / max(iteration_s, 1e-9):,.0f} steps/s")],
             [(1, f"collect {row['collect_seconds']:.2f} s  learn {row['learn_seconds']:.2f} s"), (0, "")],
             [(4, "return –" if math.isnan(row["mean_reward"]) else f"return {row['mean_reward']:.2f}"), (0, "")]]
    throws = int(row["throws_resolved"])
    if throws:
        rates = (f"success {pct(row['success_rate'])} hit {pct(row['throw_hit_rate'])} "
                 f"fall {pct(row['throw_fall_rate'])}")
        parts.append([(3.5, f"{rates} of {throws} throws"), (6, rates), (0, "")])
    if not math.isnan(row["style_share"]):
        parts.append([(2, f"style {row['style_share']:.2f}"), (0, "")])
    if row.get("behavior_loss", "") != "":
        parts.append([(5, f"imitation loss {row['behavior_loss']:.4f}"), (0, "")])
    if "Distillation/teacher_mix" in stats:
        parts.append([(3, f"teacher {100 * stats['Distillation/teacher_mix']:.0f}%"), (0, "")])
    if left_it is None:
        ends = (f"warm-up ends in {duration(clock.eta({'warm-up': warm_left}) or 0)}" if warm_left
                else "the next iteration learns")
        parts.append([(7, f"ETA – ({ends})"), (0, "ETA –")])
    elif until == "max_minutes":
        parts.append([(0, f"ETA {duration(left_it)} (max_minutes)")])
    else:
        parts.append([(1.5, f"ETA {duration(left_it)} (max_iterations)"), (0, f"ETA {duration(left_it)}")])
    return fit_line(parts, terminal_width() if width is None else width)


# ---------------------------------------------------------------------------- progress lines


class Progress:
    """A background line every ``every_s`` seconds while one phase (building the environment, a
    collection, an update) lasts longer than that; the caller only names the phase (``set``),
    with an optional note for its first line."""

    def __init__(self, every_s: float, clock=time.monotonic):
        self.every_s = every_s
        self.clock = clock
        self.phase: str | None = None
        self.note = ""
        self.noted = False
        self.since = self.shown = clock()
        self._out = sys.stdout  # where the lines go, also while a library's prints are swallowed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def set(self, phase: str | None, note: str = "") -> None:
        self.phase, self.since, self.note, self.noted = phase, self.clock(), note, False

    def unshown(self, note: str) -> str:
        """``note``, unless a line of the current phase has shown it already ("" then)."""
        return "" if self.noted and self.note == note else note

    def elapsed(self) -> float:
        return self.clock() - self.since

    def poll(self) -> str | None:
        """The line due now, if any."""
        now, phase = self.clock(), self.phase
        if phase is None or now - self.since < self.every_s or now - self.shown < self.every_s:
            return None
        self.shown = now
        note = f" ({self.note})" if self.note and not self.noted else ""
        self.noted = True
        return f"  {phase}, {now - self.since:.0f} s so far{note}"

    def _run(self) -> None:
        while not self._stop.wait(min(1.0, self.every_s)):
            line = self.poll()
            if line:
                print(line, file=self._out, flush=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
