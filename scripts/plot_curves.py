"""Learning curves of training runs: dodge success, hit and fall rate over the throws resolved in
each iteration, against env steps and against wall-clock minutes, from ``curve.csv`` files; and
where a run has walking worlds (``env.walking``), their command-tracking error against minutes.

    python scripts/plot_curves.py policies/link_cbf_state/curve.csv [LABEL=]OTHER/curve.csv ... --out results/x.png

Each argument is a ``curve.csv`` (``pacman-train`` writes one per run directory) or a published
cell's ``curve.csv.gz``, optionally
prefixed with ``LABEL=``; the curves of all arguments share the axes. ``--smooth K`` averages over
K iterations (resolved-throw weighted) so the rates of small iterations do not dominate (default:
1 % of a run's iterations, at least 10).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from pacman_rl.cli import ScriptParser, positive_int, run_script

COLUMNS = ("env_steps", "wall_seconds", "throws_resolved", "success_rate", "throw_hit_rate", "throw_fall_rate")
"""The columns of a ``curve.csv`` the plot reads."""
TRACKING = ("tracking_error_vx", "tracking_error_vy", "tracking_error_wz")
"""Optional columns: the walking worlds' mean absolute tracking error (absent in older curves)."""


def read_curve(path: Path) -> dict[str, list[float]]:
    """The columns of a ``curve.csv`` (or a published cell's ``curve.csv.gz``)."""
    import gzip

    if not path.is_file():
        raise FileNotFoundError(f"curve not found: {path} (a run directory's curve.csv, or a cell's curve.csv.gz)")
    try:
        with (gzip.open(path, "rt", newline="") if path.suffix == ".gz" else open(path, newline="")) as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: not a readable curve.csv ({type(err).__name__}: {err})") from None
    if not rows:
        raise ValueError(f"{path}: no rows")
    missing = [k for k in COLUMNS if k not in rows[0]]
    if missing:
        raise ValueError(f"{path}: not a curve.csv of pacman-train (no column {', '.join(missing)})")
    try:
        return {k: [float(r[k]) if r.get(k) not in ("", "nan", None) else math.nan for r in rows]
                for k in (*COLUMNS, *TRACKING)}
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def smoothed(rate: list[float], weight: list[float], k: int) -> list[float]:
    """Weighted running mean over the last ``k`` iterations (NaN rates carry no weight)."""
    out = []
    for i in range(len(rate)):
        num = den = 0.0
        for j in range(max(0, i - k + 1), i + 1):
            if not math.isnan(rate[j]) and weight[j] > 0:
                num += rate[j] * weight[j]
                den += weight[j]
        out.append(num / den if den else math.nan)
    return out


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("curves", nargs="+", help="[LABEL=]path/to/curve.csv")
    ap.add_argument("--out", required=True)
    ap.add_argument("--smooth", type=positive_int, default=None,
                    help="iterations averaged (default: 1 %% of the run's, ≥ 10)")
    ap.add_argument("--title", default="")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = []
    for spec in args.curves:
        label, _, path = spec.rpartition("=")
        curves.append((label or Path(path).parent.name, read_curve(Path(path))))
    tracking = any(not math.isnan(v) for _, c in curves for v in c[TRACKING[0]])
    fig, axes = plt.subplots(1, 3 if tracking else 2, figsize=(15 if tracking else 10, 3.6), dpi=80)
    axes[1].sharey(axes[0])
    for label, c in curves:
        x_steps = [s / 1e6 for s in c["env_steps"]]
        x_min = [s / 60 for s in c["wall_seconds"]]
        for key, style in (("success_rate", "-"), ("throw_hit_rate", "--"), ("throw_fall_rate", ":")):
            k = args.smooth or max(10, len(x_steps) // 100)
            y = [100 * v for v in smoothed(c[key], c["throws_resolved"], k)]
            name = key.replace("throw_", "").replace("_rate", "")
            for ax, x in zip(axes, (x_steps, x_min)):
                line = ax.plot(x, y, style, label=f"{label}: {name}")
                if key != "success_rate":
                    line[0].set_color(ax.lines[-2 if key == "throw_hit_rate" else -3].get_color())
        if tracking:  # the walking worlds' tracking error, each iteration's mean over its walking steps
            k = args.smooth or max(10, len(x_min) // 100)
            for key, style in zip(TRACKING, ("-", "--", ":")):
                ones = [0.0 if math.isnan(v) else 1.0 for v in c[key]]
                axes[2].plot(x_min, smoothed(c[key], ones, k), style, label=f"{label}: {key[-2:]}")
    axes[0].set_xlabel("env steps (millions)")
    axes[1].set_xlabel("wall-clock minutes of the run")
    axes[0].set_ylabel("% of the throws resolved per iteration")
    for ax in axes[:2]:
        ax.set_ylim(0, 100)
    for ax in axes:
        ax.grid(alpha=0.3)
    if tracking:
        axes[2].set_xlabel("wall-clock minutes of the run")
        axes[2].set_ylabel("tracking error (m/s; ωz rad/s)")
        axes[2].set_ylim(bottom=0)
        axes[2].legend(fontsize=6)
    axes[1].legend(fontsize=6, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle(args.title or "learning curves (solid: dodge success, dashed: hit, dotted: fall)", fontsize=9)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    run_script(main)
