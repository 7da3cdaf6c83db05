"""``pacman-eval --grid``: every trained cell of the perception × barrier grid in each regime,
beside the paper's table (SPEC §10).

Owns finding the cells (the latest export of each under a folder), the entries (the +filter from
each joint_cbf cell, on the true ball and on the estimate), running them (in worker processes
where asked), and the files: ``results.csv``, ``results.md`` (with the deployment rows' hand-over
/ respawn and UP / DOWN splits) and the plot. A grid that fails leaves no files.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import torch

from pacman_rl.contract import trained_with
from pacman_rl.envs.launcher import Throws, seeded_throws
from pacman_rl.eval.deployment import deployment_worlds, run_deployment_regime
from pacman_rl.eval.reset import run_reset_regime
from pacman_rl.eval.trials import PolicyAdapter, wilson_interval

PAPER = {  # SPEC §10, success % (fall % was 0 everywhere)
    ("reset", "state"): (98, 88, 96, 99), ("reset", "fixed_camera"): (86, 90, 83, 97),
    ("reset", "gimbal"): (96, 95, 91, 97), ("deployment", "state"): (96, 93, 95, 98),
    ("deployment", "fixed_camera"): (86, 89, 76, 90), ("deployment", "gimbal"): (92, 94, 90, 95),
}
BARRIER_COLUMNS = ("none", "link_cbf", "joint_cbf", "joint_cbf_filter", "joint_cbf_filter_estimate")
"""The grid's columns: each barrier mode, and the +filter twice: with the true ball and with the
estimate from the head camera (as the robot would run it)."""
COLUMN_LABELS = {"joint_cbf_filter": "+filter", "joint_cbf_filter_estimate": "+filter (estimate)"}
PAPER_COLUMN = {"none": 0, "link_cbf": 1, "joint_cbf": 2, "joint_cbf_filter": 3, "joint_cbf_filter_estimate": 3}
"""Column → the paper's value it is compared with (both +filter columns with the paper's +filter)."""
PERCEPTIONS = ("state", "fixed_camera", "gimbal")
ROWS = {"state": "state", "state_estimated": "state", "fixed_camera": "fixed_camera", "gimbal": "gimbal",
        "gimbal_tracker": "gimbal", "fixed_camera_noisy": "fixed_camera", "gimbal_noisy": "gimbal",
        "gimbal_tracker_noisy": "gimbal"}
"""The grid's rows → their perception: the paper's three, and the cells that need nothing the robot
lacks: a state cell trained on the estimate (``env.ball_source=estimator``) and a gimbal cell aimed
by the tracker (``env.gimbal_aim=tracker``), each compared with the paper's row of its perception."""
ROW_LABELS = {"state_estimated": "state (estimated)", "gimbal_tracker": "gimbal (tracker)",
              "fixed_camera_noisy": "fixed_camera (noisy depth)", "gimbal_noisy": "gimbal (noisy depth)",
              "gimbal_tracker_noisy": "gimbal (tracker, noisy depth)"}
"""Rows beside the paper's: ``_noisy`` the camera cells evaluated with the training's depth
randomisation on (``--camera-noise train``; the paper's benchmark is clean)."""


def cell_row(perception: str, ball_source: str = "truth", gimbal_aim: str = "oracle") -> str:
    """The grid row of a cell trained with ``perception``, ``ball_source`` and ``gimbal_aim``."""
    if perception == "state" and ball_source == "estimator":
        return "state_estimated"
    if perception == "gimbal" and gimbal_aim == "tracker":
        return "gimbal_tracker"
    return perception


def grid_column(barrier: str, ball_source: str = "truth") -> str:
    """The grid column of a row of results: its barrier mode, the +filter split by its ball."""
    return "joint_cbf_filter_estimate" if barrier == "joint_cbf_filter" and ball_source == "estimator" else barrier


def find_cells(runs_dir: str | Path) -> dict[tuple[str, str], Path]:
    """Latest export of every (barrier, row) training cell under ``runs_dir`` (row: ``cell_row`` of
    the perception, ball source and gimbal aim its ``policy.json`` records)."""
    cells: dict[tuple[str, str], tuple[float, Path]] = {}
    for meta_path in Path(runs_dir).rglob("export/policy.json"):
        meta = json.loads(meta_path.read_text())
        perception = meta.get("perception", "state")
        if perception not in PERCEPTIONS:
            continue
        key = (meta.get("barrier", "none"), cell_row(perception, trained_with(meta, "ball_source", "truth"),
                                                     trained_with(meta, "gimbal_aim", "oracle")))
        mtime = meta_path.stat().st_mtime
        if key not in cells or mtime > cells[key][0]:
            cells[key] = (mtime, meta_path.with_name("policy.pt"))
    if not cells:
        raise FileNotFoundError(f"no exported policies (export/policy.json) under {runs_dir}")
    return {k: v[1] for k, v in cells.items()}


def find_walk_policy(runs_dir: str | Path) -> Path | None:
    """Latest export of a walk policy (perception ``none``) under ``runs_dir``."""
    found = [(p.stat().st_mtime, p) for p in Path(runs_dir).rglob("export/policy.json")
             if json.loads(p.read_text()).get("perception") == "none"]
    return max(found)[1].with_name("policy.pt") if found else None


def run_grid(runs_dir: str | Path, out: str | Path, throws_n: int = 100, seed: int = 0, device: str = "auto",
             num_envs: int | None = None, regimes=("reset", "deployment"), rounds: int = 12,
             jobs: int = 1, ball_source: str = "truth", handover: str = "throw",
             walk_policy: str | Path | None = None, camera_noise: str = "off") -> list[dict]:
    """Every cell (and +filter from each joint_cbf cell) in each regime → results.csv, results.md, plot.

    The deployment regime needs a walk policy (configs/walk.yaml): ``walk_policy`` (an export), else
    the latest export of one under ``runs_dir``; every deployment row records which.
    ``jobs`` > 1 evaluates that many entries at once in worker processes (same rows, same order).
    Each cell runs as it was trained (its ball source, its gimbal aim); ``ball_source`` applies to
    the entries of the cells trained on the truth that read the ball (state cells, +filter
    entries); the camera cells without the filter read no ball and run as they are (each row
    records its source). A joint_cbf cell's +filter runs twice, with the true ball and with the
    estimate (``joint_cbf_filter_estimate``), unless both read the estimate anyway.
    The input is checked before anything runs, and ``out`` is written only once every row is in,
    so a grid that fails leaves nothing behind. ``handover``: the deployment regime's
    (``switch.HANDOVERS``), recorded in every deployment row."""
    if not Path(runs_dir).is_dir():
        raise FileNotFoundError(f"no such folder: {runs_dir} (--grid takes the folder that holds the training runs)")
    cells = find_cells(runs_dir)
    walk_path = find_walk_policy(runs_dir) if walk_policy is None else Path(walk_policy)
    if walk_policy is not None and not walk_path.exists():
        raise FileNotFoundError(f"--walk-policy {walk_policy}: no such file or folder (an export of configs/walk.yaml)")
    if "deployment" in regimes and walk_path is None:
        raise FileNotFoundError(f"no walk policy export (perception 'none') under {runs_dir}: the deployment regime "
                                f"needs one (pacman-train --config walk.yaml --run-dir {Path(runs_dir) / 'walk'}, or "
                                "--walk-policy DIR), or evaluate the reset regime only (--regime reset)")
    throws = seeded_throws(throws_n, seed)
    entries = []
    for (barrier, row), path in sorted(cells.items()):
        perception = ROWS[row]
        own = "estimator" if row == "state_estimated" else ball_source  # what the cell's ball reads
        variants = [(barrier, False, own if perception == "state" else "truth")]
        if barrier == "joint_cbf":
            variants.append(("joint_cbf_filter", True, own))
            if own != "estimator":  # the +filter as the robot would run it: on the estimate
                variants.append(("joint_cbf_filter", True, "estimator"))
        noises = ["off"] if perception == "state" else {"off": ["off"], "train": ["train"],
                                                        "both": ["off", "train"]}[camera_noise]
        for column, use_filter, source in variants:
            for regime in regimes:
                for noise in noises:
                    entries.append(dict(regime=regime, perception=perception,
                                        row=row + ("_noisy" if noise == "train" else ""), barrier=column,
                                        policy=str(path), use_filter=use_filter, ball_source=source,
                                        gimbal_aim="tracker" if row == "gimbal_tracker" else "oracle",
                                        camera_noise=noise))
    for i, entry in enumerate(entries):
        entry["label"] = f"grid entry {i + 1}/{len(entries)}"
    run = functools.partial(_grid_entry, throws=throws, seed=seed, device=device, num_envs=num_envs,
                            rounds=rounds, walk_path=str(walk_path) if walk_path else None, handover=handover)
    if jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs, mp_context=_worker_context(device), initializer=_grid_worker_init,
                                 initargs=(jobs,)) as pool:
            rows = list(pool.map(run, entries))
    else:
        rows = [run(entry) for entry in entries]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from pacman_rl.eval.benchmark import throws_record

    (out / "throws.json").write_text(json.dumps(throws_record("reset", throws_n, seed)))
    if "deployment" in regimes:
        (out / "deployment_throws.json").write_text(json.dumps(throws_record("deployment", throws_n, seed, rounds)))
    _write_csv(rows, out / "results.csv")
    (out / "results.md").write_text(results_markdown(rows, throws_n, seed))
    plot_success_vs_observability(rows, out / "success_vs_observability.png")
    return rows


WORKER_PRELOAD = ["pacman_rl.eval.grid", "pacman_rl.eval.benchmark"]
"""What the CPU grid's fork server imports once, before it forks each worker."""


def _worker_context(device: str):
    """The workers' start method. On the CPU a fork server that has imported the evaluation code
    (torch, Warp, MuJoCo-Warp: about 9 s of a 2-core machine's time per process) forks each
    worker, which then starts at once; it has run nothing yet, so no thread pool is forked. With
    a GPU a fresh interpreter per worker (spawn): a process forked after CUDA is touched cannot
    use it."""
    import multiprocessing

    if device == "cpu" or (device == "auto" and not torch.cuda.is_available()):
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(WORKER_PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


def _grid_worker_init(jobs: int) -> None:
    import os

    torch.set_num_threads(max(1, (os.cpu_count() or 1) // jobs))


def _grid_entry(entry: dict, throws: Throws, seed: int, device: str, num_envs: int | None, rounds: int,
                walk_path: str | None, handover: str = "throw") -> dict:
    """One row of the grid: one policy (+filter or not) in one regime, on the sweep's throw set."""
    print(f"{entry.get('label', 'grid entry')}: {entry['regime']} {entry.get('row', entry['perception'])} "
          f"{grid_column(entry['barrier'], entry.get('ball_source', 'truth'))} ...", flush=True)
    from pacman_rl.eval.benchmark import camera_overrides, walk_adapter

    policy = PolicyAdapter(entry["policy"], entry["perception"], entry["use_filter"], entry.get("ball_source", "truth"),
                           entry.get("gimbal_aim", "oracle"))
    overrides = camera_overrides(entry.get("camera_noise", "off"))
    if entry["regime"] == "deployment":
        res = run_deployment_regime(policy, walk_adapter(walk_path), deployment_worlds(len(throws), rounds),
                                    rounds, device, seed, handover=handover, overrides=overrides)
    else:
        res = run_reset_regime(policy, throws, device, num_envs, seed, overrides=overrides)
    lo, hi = wilson_interval(res.successes, res.n)
    row = entry.get("row", entry["perception"])
    print(f"{entry['regime']:10s} {row:15s} {grid_column(entry['barrier'], policy.ball_source):25s} "
          f"{res.summary()}", flush=True)
    split = res.split()
    return dict(regime=entry["regime"], perception=entry["perception"], row=row, barrier=entry["barrier"],
                policy=entry["policy"], ball_source=policy.ball_source, gimbal_aim=policy.gimbal_aim,
                successes=res.successes, throws=res.n,
                falls=sum(res.falls),
                success_pct=100 * res.successes / res.n, ci_low=100 * lo, ci_high=100 * hi,
                fall_pct=100 * sum(res.falls) / res.n, recovery_falls=res.extra.get("recovery_falls", 0),
                handover=res.extra.get("handover", ""), camera_noise=entry.get("camera_noise", "off"),
                walk_policy=walk_path if entry["regime"] == "deployment" else "",
                **{f"{part.lower().replace(' ', '_')}_{what}": split.get(part, (0, 0))[i] for part in SPLIT_COLUMNS
                   for i, what in enumerate(("successes", "throws"))})


SPLIT_COLUMNS = ("UP", "DOWN", "handover", "handover UP", "handover DOWN", "respawn")
"""The parts of each row's throws that ``results.csv`` gives apart (successes and throws of each):
the threats, and in the deployment regime how each trial began (``trials.START_KINDS``)."""


def _write_csv(rows: list[dict], path: Path) -> None:
    import csv

    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _row_label(row: str) -> str:
    return ROW_LABELS.get(row, row)


def results_markdown(rows: list[dict], throws_n: int, seed: int) -> str:
    """The paper's table layout: ours (95 % interval) | paper | difference, per cell; the rows of
    the estimated state cell and the tracker-aimed gimbal cell (where measured) beside the paper's
    row of their perception, the +filter on the estimate beside the +filter on the truth."""
    by = {(r["regime"], r.get("row", r["perception"]), grid_column(r["barrier"], r.get("ball_source", "truth"))): r
          for r in rows}
    estimated = sorted({f"{_row_label(r.get('row', r['perception']))}/{r['barrier']}" for r in rows
                        if r.get("ball_source") == "estimator" and r.get("row") != "state_estimated"
                        and grid_column(r["barrier"], "estimator") != "joint_cbf_filter_estimate"})  # not evident
    source = (f" The ball of {', '.join(estimated)} is the head camera's estimate (estimator.py), "
              "not the truth." if estimated else "")
    extra = sorted({(r["regime"], r["row"]) for r in rows if r.get("row") in ROW_LABELS},
                   key=lambda k: (k[0] != "reset", k[1]))
    deployed_n = sorted({r["throws"] for r in rows if r["regime"] == "deployment"})
    over = (f"{throws_n} seeded throws" if not deployed_n else
            f"{throws_n} seeded reset throws and {'/'.join(map(str, deployed_n))} deployment throws")
    lines = [f"Success % over {over} (seed {seed}); each cell: ours [95 % Wilson] / paper (Δ)."
             + source, "", "| regime | perception | " + " | ".join(COLUMN_LABELS.get(c, c) for c in BARRIER_COLUMNS)
             + " |", "|---|---|" + "---|" * len(BARRIER_COLUMNS)]
    asked = {r["regime"] for r in rows}
    table = [key for key in PAPER if key[0] in asked]  # only the regimes evaluated
    for regime, row in extra:  # after the paper's row of its perception
        at = table.index((regime, ROWS[row])) + 1
        while at < len(table) and table[at][0] == regime and table[at][1] in ROW_LABELS:
            at += 1
        table.insert(at, (regime, row))
    for regime, row in table:
        paper = PAPER[(regime, ROWS[row])]
        cells = []
        for column in BARRIER_COLUMNS:
            ref = paper[PAPER_COLUMN[column]]
            r = by.get((regime, row, column))
            if r is None:
                cells.append(f"— / {ref}")
            else:
                cells.append(f"{r['success_pct']:.0f} [{r['ci_low']:.0f}, {r['ci_high']:.0f}] / {ref} "
                             f"({round(r['success_pct']) - ref:+d})")  # Δ of the shown figures
        lines.append(f"| {regime} | {_row_label(row)} | " + " | ".join(cells) + " |")
    if extra:
        lines += ["", "state (estimated): a state cell trained on the estimate (env.ball_source=estimator), run on "
                  "it; gimbal (tracker): a gimbal cell whose gimbal the tracker aims from its own camera's estimate "
                  "(env.gimbal_aim=tracker); noisy depth: a camera cell evaluated with the training's depth "
                  "randomisation on (--camera-noise train: dropout, depth noise, edge flicker, the wobbling clutter; "
                  "seeded), the paper's benchmark being clean; each is compared with the paper's row of its "
                  "perception."]
    falls = [r for r in rows if r["falls"]]
    name = lambda r: f"{_row_label(r.get('row', r['perception']))}/{r['barrier']}"  # noqa: E731
    lines += ["", f"Falls: {sum(r['falls'] for r in rows)} over all cells"
              + (" (" + ", ".join(f"{r['regime']} {name(r)}: {r['falls']}" for r in falls) + ")"
                 if falls else "")]
    deployed = [r for r in rows if r["regime"] == "deployment"]
    handovers = sorted({r.get("handover") for r in deployed if r.get("handover")})
    walks = sorted({str(r.get("walk_policy")) for r in deployed if r.get("walk_policy")})
    if handovers:
        lines += ["", f"Deployment hand-over: {', '.join(handovers)} (throw: the walk policy holds the robot at "
                  "its station and the dodge policy takes over at the throw, no blend, as the paper runs it; "
                  "station: the dodge policy stands at the station before the throw)"
                  + (f"; walk policy: {', '.join(walks)}." if walks else ".")]
    if deployed:
        lines += ["", "Recovery falls (deployment, outside the trial windows: the dodge policy's 0.5 s after a "
                  "window, the walk back under the walk policy, and with the station hand-over the blend): "
                  + ", ".join(f"{name(r)}: {r.get('recovery_falls', 0)}" for r in deployed)]
        split = [r for r in deployed if r.get("handover_throws")]
        if split:
            lines += ["", "Deployment throws by how they began (hand-over: the walk policy kept the robot until the "
                      "throw; respawn: the robot had just been put at its station, a world's first throw or the one "
                      "after a fall) and by threat:", "",
                      "| cell | hand-over [95 % Wilson] | hand-over UP | hand-over DOWN | respawn | UP | DOWN |",
                      "|---|---|---|---|---|---|---|"]
            for r in split:
                s, n = r["handover_successes"], r["handover_throws"]
                lo, hi = wilson_interval(s, n)
                parts = " | ".join(f"{r[k + '_successes']}/{r[k + '_throws']}"
                                   for k in ("handover_up", "handover_down", "respawn", "up", "down"))
                lines.append(f"| {name(r)} | {s}/{n} = {100 * s / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] | "
                             f"{parts} |")
    return "\n".join(lines) + "\n"


def plot_success_vs_observability(rows: list[dict], path: Path) -> None:
    """Success per column across the rows, by observability: state oracle, state (estimated), gimbal,
    gimbal (tracker), fixed camera (deployment where measured, else reset; rows not measured are left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"state": "state oracle", "state_estimated": "state (estimated)", "gimbal": "gimbal",
              "gimbal_tracker": "gimbal (tracker)", "fixed_camera": "fixed camera"}
    present = {r.get("row", r["perception"]) for r in rows}
    order = [k for k in labels if k in present or k in PERCEPTIONS]
    regime = "deployment" if any(r["regime"] == "deployment" for r in rows) else "reset"
    fig, ax = plt.subplots(figsize=(5.5, 3.5), dpi=120)
    by = {(r.get("row", r["perception"]), grid_column(r["barrier"], r.get("ball_source", "truth"))): r
          for r in rows if r["regime"] == regime}
    for k, column in enumerate(BARRIER_COLUMNS):
        cells = [by.get((p, column)) for p in order]
        if not any(cells):
            continue
        xs = [i + 0.04 * (k - 2) for i in range(len(order))]  # side by side, so equal values stay visible
        # NaN where a cell has no policy: the line breaks there instead of running through it; the
        # bars clamped (the Wilson bound of 100 % can round to a hair below it)
        ys = [r["success_pct"] if r else float("nan") for r in cells]
        err = [[max(0.0, r["success_pct"] - r["ci_low"]) if r else float("nan") for r in cells],
               [max(0.0, r["ci_high"] - r["success_pct"]) if r else float("nan") for r in cells]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=COLUMN_LABELS.get(column, column))
    ax.set_xticks(range(len(order)), [labels[k] for k in order], fontsize=7)
    ax.set_ylabel(f"{regime} success %")
    ax.set_xlabel("observability →  less")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
