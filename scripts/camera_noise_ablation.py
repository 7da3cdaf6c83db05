"""Which of the training's depth randomisations costs a camera policy its points.

    python scripts/camera_noise_ablation.py --policy policies/link_cbf_fixedcam/export [--throws 100] [--out DIR]
    python scripts/camera_noise_ablation.py --policy ... --clutter [--out DIR]

The reset regime's seeded throws under ``--camera-noise train`` (the training's randomisation, on
in evaluation), once with each knob alone (the others set to 0) and once with every knob but the
clutter, beside the clean and the fully noisy figure: the same throws every time. Writes
``ablation.md`` and ``ablation.json`` to ``--out`` where given.

``--clutter``: what of the clutter costs the points instead, the other knobs off and the clutter in
every world: as trained, static, behind the ball (at 4.4–4.5 m, where it hides a ball only at the
far end of its flight), static and behind, one blob always there, small blobs only (``clutter.md``,
``clutter.json``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pacman_rl.cli import ScriptParser, positive_int, run_script  # noqa: E402

KNOBS = {
    "dropout": ("env.camera.ball_dropout", "env.camera.pixel_dropout"),
    "depth error": ("env.camera.depth_offset", "env.camera.depth_jitter"),
    "edge flicker": ("env.camera.edge_flicker",),
    "clutter": ("env.camera.clutter_fraction",),
}
"""The randomisations of ``env.camera`` (``randomize_depth`` and ``Clutter``), each by the fields that
turn it off at 0."""


def cases() -> list[tuple[str, str, list[str]]]:
    """(name, camera noise, overrides) of each evaluation: clean, all the noise, each knob alone,
    all but the clutter."""
    def off(*names):
        return [f"{field}=0.0" for n in names for field in KNOBS[n]]

    rows = [("clean", "off", []), ("all of the training's noise", "train", [])]
    rows += [(f"{name} alone", "train", off(*(k for k in KNOBS if k != name))) for name in KNOBS]
    rows.append(("all but the clutter", "train", off("clutter")))
    return rows


def clutter_cases() -> list[tuple[str, str, list[str]]]:
    """(name, camera noise, overrides) of ``--clutter``: the clutter alone in every world, varied."""
    base = [f"{field}=0.0" for n in KNOBS if n != "clutter" for field in KNOBS[n]] + ["env.camera.clutter_fraction=1.0"]
    static = ["env.camera.clutter_lateral_walk=0.0", "env.camera.clutter_depth_walk=0.0"]
    behind = ["env.camera.clutter_depth=[4.4,4.51]"]
    variants = [("clean", "off", []), ("in every world, as trained", "train", []),
                ("static (no wobble)", "train", static), ("behind the ball (4.4-4.5 m)", "train", behind),
                ("behind the ball, static", "train", behind + static),
                ("one blob, always there", "train", ["env.camera.clutter_blobs=1", "env.camera.clutter_chance=1.0"]),
                ("small blobs only (half-size 4-5 %)", "train", ["env.camera.clutter_half_size=[0.04,0.05]"])]
    return [(name, noise, sets if noise == "off" else base + sets) for name, noise, sets in variants]


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="a camera policy's export")
    ap.add_argument("--throws", type=positive_int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None, help="write ablation.md and ablation.json here")
    ap.add_argument("--clutter", action="store_true",
                    help="the clutter's anatomy instead (clutter.md and clutter.json): see the module docstring")
    args = ap.parse_args(argv)
    from pacman_rl.eval.benchmark import evaluate
    from pacman_rl.eval.trials import PolicyAdapter, wilson_interval

    if PolicyAdapter(args.policy).perception not in ("fixed_camera", "gimbal"):
        raise ValueError(f"--policy {args.policy}: a camera policy's export is needed (the noise is the camera's)")
    rows = []
    stem = "clutter" if args.clutter else "ablation"
    for name, noise, sets in (clutter_cases() if args.clutter else cases()):
        res = evaluate(args.policy, args.throws, args.seed, "reset", args.device, camera_noise=noise, overrides=sets)
        lo, hi = wilson_interval(res.successes, res.n)
        split = res.split()
        rows.append(dict(case=name, camera_noise=noise, overrides=sets, successes=res.successes, throws=res.n,
                         ci=[100 * lo, 100 * hi], falls=sum(res.falls), up=split["UP"][0], down=split["DOWN"][0]))
        print(f"{name}: {res.summary()}", flush=True)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        lines = [f"{args.policy} on {args.throws} seeded reset throws (seed {args.seed}), "
                 f"`python scripts/camera_noise_ablation.py{' --clutter' if args.clutter else ''}`:", "",
                 "| depth | dodged [95 % Wilson] | change against clean | falls | UP | DOWN |",
                 "|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['case']} | {r['successes']}/{r['throws']} [{r['ci'][0]:.0f}, {r['ci'][1]:.0f}] | "
                         f"{r['successes'] - rows[0]['successes']:+d} | {r['falls']} | {r['up']} | {r['down']} |")
        (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
        (out / f"{stem}.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    run_script(main)
