"""``pacman-eval --camera-perturb``: a camera policy under fixed perturbations of its camera.

A real robot's camera is not the trained one: another mount, a tilted head, other intrinsics.
The sweep runs the reset regime (the same seeded throws at every point) with the head camera
moved, one axis at a time: each ``AXES`` entry maps a perturbation to the scene's camera fields
(``sim.camera_pitch``, ``sim.camera_yaw``, ``sim.camera_roll``, ``sim.camera_fovy``,
``sim.camera_offset``) relative to the camera the policy was trained with (its ``policy.json``).
It writes ``camera_sweep.csv``, ``camera_sweep.md`` and ``camera_sweep.png``. Owns the parsing,
the points and the files; the regime is ``reset.py``'s.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from pacman_rl.sim.scene import OCCLUDER_GROUPS

AXES = {
    "pitch": ("degrees", "the camera pitched up by this (down where negative)"),
    "yaw": ("degrees", "the camera turned left by this about the torso's z"),
    "roll": ("degrees", "the camera rolled by this about its viewing axis"),
    "fovy": ("%", "the vertical field of view this much wider (narrower where negative)"),
    "x": ("cm", "the camera this far forward on its mount"),
    "y": ("cm", "the camera this far to the left on its mount"),
    "z": ("cm", "the camera this far up on its mount"),
    "occluders": ("", "what of the robot hides the ball: collision (its capsules) or visual (its meshes)"),
}
"""The perturbation axes of ``--camera-perturb``: unit and meaning."""
CATEGORIES = {"occluders": tuple(OCCLUDER_GROUPS)}
"""The axes whose values are names (``env.camera.occluders``), not numbers; the first is the
default."""


def _trained(axis: str, meta: dict):
    """The value of a named axis the policy was trained with (``policy.json``; older exports
    name no occluders: they traced the collision capsules)."""
    return meta["depth"].get(axis, CATEGORIES[axis][0])


def parse_perturbations(items: list[str]) -> dict[str, list[float]]:
    """``["pitch=-3,0,3", "fovy=-5,0,5"]`` → {axis: values}; one line naming the item when bad."""
    axes: dict[str, list[float]] = {}
    for item in items:
        name, _, values = item.partition("=")
        name = name.strip()
        if name not in AXES or not values:
            raise ValueError(f"--camera-perturb {item!r}: expected AXIS=V1,V2,... with AXIS one of "
                             f"{', '.join(AXES)} (units: " + ", ".join(f"{k} {u}" for k, (u, _) in AXES.items()) + ")")
        if name in CATEGORIES:
            axes[name] = [v.strip() for v in values.split(",") if v.strip()]
            if not set(axes[name]) <= set(CATEGORIES[name]):
                raise ValueError(f"--camera-perturb {item!r}: the values must be among {', '.join(CATEGORIES[name])}")
            continue
        try:
            axes[name] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--camera-perturb {item!r}: the values must be numbers") from None
    return axes


def perturbation_overrides(axis: str, value, meta: dict) -> list[str]:
    """The env-config overrides of one point: the trained camera of ``meta`` (``policy.json``),
    perturbed by ``value`` along ``axis``."""
    pitch, fovy = float(meta["depth"]["pitch"]), float(meta["depth"]["fovy"])
    offset = [0.0, 0.0, 0.0]
    sets = {"sim.camera_pitch": pitch, "sim.camera_fovy": fovy, "sim.camera_yaw": 0.0, "sim.camera_roll": 0.0}
    if axis == "pitch":
        sets["sim.camera_pitch"] = pitch + value
    elif axis in ("yaw", "roll"):
        sets[f"sim.camera_{axis}"] = value
    elif axis == "fovy":
        sets["sim.camera_fovy"] = fovy * (1 + value / 100)
    elif axis in CATEGORIES:
        return [f"{k}={v!r}" for k, v in sets.items()] + [f"env.camera.{axis}={value}"]
    else:
        offset["xyz".index(axis)] = value / 100
    return [f"{k}={v!r}" for k, v in sets.items()] + [f"sim.camera_offset=[{offset[0]!r},{offset[1]!r},{offset[2]!r}]"]


def run_camera_sweep(policy_spec: str, axes: dict[str, list[float]], throws_n: int = 100, seed: int = 0,
                     device: str = "auto", out: str | Path | None = None, camera_noise: str = "off",
                     num_envs: int | None = None) -> list[dict]:
    """Each point of ``axes`` (the unperturbed camera once, as 0 of every axis) on ``throws_n``
    seeded reset throws; rows of (axis, value, successes, throws, falls, Wilson interval, UP/DOWN);
    the files in ``out`` where given (written once every point is in)."""
    from pacman_rl.eval.benchmark import evaluate
    from pacman_rl.eval.trials import PolicyAdapter, wilson_interval

    policy = PolicyAdapter(policy_spec)
    if policy.perception not in ("fixed_camera", "gimbal"):
        raise ValueError(f"--camera-perturb moves a camera: this {policy.perception} policy reads none")
    trained = {a: _trained(a, policy.meta) if a in CATEGORIES else 0.0 for a in axes}
    points = [("none", 0.0)] + [(a, v) for a, vs in axes.items() for v in vs if v != trained[a]]
    rows, base = [], None
    for axis, value in points:
        sets = perturbation_overrides(axis if axis != "none" else "pitch", value, policy.meta)
        print(f"camera sweep: {_point(axis, value)} ...", flush=True)
        res = evaluate(policy_spec, throws_n, seed, "reset", device, num_envs, camera_noise=camera_noise,
                       overrides=sets)
        lo, hi = wilson_interval(res.successes, res.n)
        split = res.split()
        row = dict(axis=axis, value=value, unit=AXES.get(axis, ("", ""))[0], successes=res.successes, throws=res.n,
                   success_pct=100 * res.successes / res.n, ci_low=100 * lo, ci_high=100 * hi, falls=sum(res.falls),
                   up=f"{split['UP'][0]}/{split['UP'][1]}", down=f"{split['DOWN'][0]}/{split['DOWN'][1]}")
        print(f"camera sweep: {_point(axis, value)}: {res.summary()}", flush=True)
        base = row if axis == "none" else base
        rows.append(row)
    for row in rows:
        row["change_pts"] = row["success_pct"] - base["success_pct"]
    if out is not None:
        write_sweep(rows, Path(out), policy_spec, throws_n, seed, camera_noise)
    return rows


def _point(axis: str, value) -> str:
    """A sweep point in words: ``pitch +3 degrees``, ``occluders visual``."""
    if axis in CATEGORIES:
        return f"{axis} {value}"
    return f"{axis} {value:+g} {AXES.get(axis, ('', ''))[0]}".rstrip()


def write_sweep(rows: list[dict], out: Path, policy_spec: str, throws_n: int, seed: int, camera_noise: str) -> None:
    """``camera_sweep.csv``, ``camera_sweep.md`` (a table, the change against the trained camera)
    and ``camera_sweep.png`` (success against each axis's perturbation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "camera_sweep.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lines = [f"{policy_spec} on {throws_n} seeded reset throws (seed {seed}) a point, camera noise {camera_noise}; "
             "each perturbation relative to the trained camera (policy.json), one axis at a time.", "",
             "| perturbation | dodged [95 % Wilson] | change | falls | UP | DOWN |", "|---|---|---|---|---|---|"]
    for r in rows:
        what = "trained camera" if r["axis"] == "none" else _point(r["axis"], r["value"])
        lines.append(f"| {what} | {r['successes']}/{r['throws']} = {r['success_pct']:.0f} % "
                     f"[{r['ci_low']:.0f}, {r['ci_high']:.0f}] | {r['change_pts']:+.0f} | {r['falls']} | {r['up']} | "
                     f"{r['down']} |")
    (out / "camera_sweep.md").write_text("\n".join(lines) + "\n")
    (out / "camera_sweep.json").write_text(json.dumps(rows, indent=1))
    axes = [a for a in AXES if any(r["axis"] == a for r in rows)]
    base = next(r for r in rows if r["axis"] == "none")
    fig, plots = plt.subplots(1, max(1, len(axes)), figsize=(3.2 * max(1, len(axes)), 3), dpi=100, squeeze=False)
    for ax, name in zip(plots[0], axes):
        if name in CATEGORIES:  # the trained category is the base row (the sweep skips it)
            swept = {r["value"]: r for r in rows if r["axis"] == name}
            pts = [(i, swept.get(c, base)) for i, c in enumerate(CATEGORIES[name])]
            ax.set_xticks(range(len(CATEGORIES[name])), CATEGORIES[name])
        else:
            pts = sorted([(0.0, base)] + [(r["value"], r) for r in rows if r["axis"] == name], key=lambda p: p[0])
        xs = [p[0] for p in pts]
        ys = [p[1]["success_pct"] for p in pts]
        err = [[max(0.0, p[1]["success_pct"] - p[1]["ci_low"]) for p in pts],  # a bound rounds a hair past the value
               [max(0.0, p[1]["ci_high"] - p[1]["success_pct"]) for p in pts]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3)
        ax.set_xlabel(f"{name} ({AXES[name][0]})" if AXES[name][0] else name)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    plots[0][0].set_ylabel("reset throws dodged %")
    fig.suptitle(Path(policy_spec).parent.name if Path(policy_spec).name == "export" else policy_spec, fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "camera_sweep.png")
    plt.close(fig)
