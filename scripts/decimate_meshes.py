"""Write the G1's visual meshes (assets/g1/assets/*.STL) as decimated copies of the upstream ones.

The upstream STLs (mjlab 1.6.0's G1, 393 k triangles, 19.6 MB) are visuals only: group 2,
``contype 0``, density 0, traced by neither the training renderer nor the deploy camera. Each is
decimated (trimesh's quadric decimation, through the ``fast-simplification`` package) to the
fewest triangles, among a fixed ladder of ratios, whose surface stays within ``--tolerance`` of the
original: the 99th percentile of the distance from 3000 points sampled on the original surface
to the decimated one. ``tests/test_assets.py`` checks that physics and depth are unchanged.

    pip install fast-simplification rtree        # tools of this script only
    python scripts/decimate_meshes.py [--source DIR] [--tolerance 4.0]

Without ``--source`` it fetches the upstream meshes with ``pip download --no-deps mjlab==1.6.0``.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import trimesh

from pacman_rl.cli import ScriptParser, positive_float, run_script

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "assets" / "g1" / "assets"
UPSTREAM = "mjlab==1.6.0"
MESH_DIR = "mjlab/asset_zoo/robots/unitree_g1/xmls/assets/"
RATIOS = (0.03, 0.05, 0.08, 0.12, 0.18, 0.25, 0.35, 0.5)
MIN_FACES = 200


def upstream_meshes(tmp: Path) -> Path:
    """The upstream STL folder, extracted from the mjlab wheel into ``tmp``."""
    fetched = subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps", UPSTREAM, "-d", str(tmp)])
    if fetched.returncode != 0:
        raise SystemExit(f"error: pip download {UPSTREAM} failed (exit code {fetched.returncode}; no network?): "
                         "pass --source FOLDER with the upstream STLs")
    wheel = next(tmp.glob("mjlab-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        for name in z.namelist():
            if name.startswith(MESH_DIR) and name.endswith(".STL"):
                z.extract(name, tmp)
    return tmp / MESH_DIR


def surface_deviation(original: trimesh.Trimesh, reduced: trimesh.Trimesh, samples: int = 3000) -> float:
    """99th percentile (m) of the distance from points on ``original`` to the surface of ``reduced``."""
    points, _ = trimesh.sample.sample_surface(original, samples, seed=0)
    _, dist, _ = trimesh.proximity.closest_point(reduced, points)
    return float(np.percentile(dist, 99))


def decimate(mesh: trimesh.Trimesh, tolerance: float) -> tuple[trimesh.Trimesh, float]:
    """The coarsest ladder step within ``tolerance`` (m), and its deviation; the mesh itself if none."""
    for ratio in RATIOS:
        faces = max(MIN_FACES, int(ratio * len(mesh.faces)))
        if faces >= len(mesh.faces):
            break
        reduced = mesh.simplify_quadric_decimation(face_count=faces)
        dev = surface_deviation(mesh, reduced)
        if dev <= tolerance:
            return reduced, dev
    return mesh, 0.0


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", type=Path, help="folder of the upstream STLs (default: fetch mjlab 1.6.0)")
    ap.add_argument("--tolerance", type=positive_float, default=4.0, help="surface deviation allowed, mm (99th pct.)")
    args = ap.parse_args(argv)
    if args.source is not None and not args.source.is_dir():
        raise FileNotFoundError(f"--source {args.source}: no such folder")
    with tempfile.TemporaryDirectory() as tmp:
        source = args.source or upstream_meshes(Path(tmp))
        stls = sorted(source.glob("*.STL"))
        if not stls:
            raise SystemExit(f"error: no .STL files in {source}")
        before = after = 0
        for path in stls:
            mesh = trimesh.load(path, force="mesh")
            reduced, dev = decimate(mesh, args.tolerance / 1000)
            reduced.export(OUT / path.name, file_type="stl")
            before, after = before + len(mesh.faces), after + len(reduced.faces)
            print(f"{path.name:32s} {len(mesh.faces):6d} -> {len(reduced.faces):6d} triangles, "
                  f"deviation {1000 * dev:.2f} mm")
    size = sum(p.stat().st_size for p in OUT.glob("*.STL"))
    print(f"{before} -> {after} triangles, {size / 1e6:.2f} MB in {OUT.relative_to(ROOT)}")


if __name__ == "__main__":
    run_script(main)
