"""The shipped robot asset: what the physics and the camera see of it is fixed, and the tree stays small.

The G1's visual meshes (group 2, ``contype 0``, density 0) are decimated copies of the upstream
STLs (``scripts/decimate_meshes.py``, assets/g1/README.md). Nothing the simulator or the policy
reads may depend on them. ``tests/data/g1_fingerprint.json`` was recorded from the upstream,
full-resolution meshes (``python tests/test_assets.py --write``, with commit 2358895's meshes and
the scene's pinned ``SCENE_EXTENT``): every
collision geom, every body's mass and inertia, the joints, and the masked depth frames of the
training camera (supersampled 64 × 36, so a changed geom would show) and of the deploy backend's
ray-cast camera for a few ball placements, one of them behind the robot's arm.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from pacman_rl import PROJECT_ROOT
from pacman_rl.config import SimCfg
from pacman_rl.sim.scene import build_model, build_spec

FINGERPRINT = Path(__file__).parent / "data" / "g1_fingerprint.json"
TREE_LIMIT_BYTES = 30_000_000
"""The tracked tree travels with every GPU call beside a wheel part, under 64 MiB in all (README,
"Trained policies"): it must stay under 30 MB with every grid cell published."""
BALLS = ((1.5, 0.0, 1.3), (2.5, -0.6, 1.0), (0.8, 0.35, 1.35))
"""Ball centres in the world for the depth frames (robot at the origin facing +x): ahead, off to
the side and farther, and near and to the left (large in the image)."""


def _visual_free(gimbal: bool) -> mujoco.MjModel:
    """The scene with every mesh geom and mesh removed (what the physics and camera must equal)."""
    spec = build_spec(SimCfg(), gimbal=gimbal)
    for geom in [g for g in spec.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]:
        spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    return spec.compile()


def physics_fingerprint(m: mujoco.MjModel) -> dict:
    """Everything the dynamics read of the robot: collision geoms, bodies' inertial properties, joints."""
    geoms = [g for g in range(m.ngeom) if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH]
    g = np.array(geoms)
    return {
        "geom_type": m.geom_type[g].tolist(), "geom_bodyid": m.geom_bodyid[g].tolist(),
        "geom_contype": m.geom_contype[g].tolist(), "geom_conaffinity": m.geom_conaffinity[g].tolist(),
        "geom_group": m.geom_group[g].tolist(), "geom_size": m.geom_size[g].tolist(),
        "geom_pos": m.geom_pos[g].tolist(), "geom_quat": m.geom_quat[g].tolist(),
        "geom_friction": m.geom_friction[g].tolist(), "geom_rbound": m.geom_rbound[g].tolist(),
        "body_mass": m.body_mass.tolist(), "body_inertia": m.body_inertia.tolist(),
        "body_ipos": m.body_ipos.tolist(), "body_iquat": m.body_iquat.tolist(),
        "body_pos": m.body_pos.tolist(), "body_quat": m.body_quat.tolist(),
        "body_subtreemass": m.body_subtreemass.tolist(),
        "dof_armature": m.dof_armature.tolist(), "dof_damping": m.dof_damping.tolist(),
        "jnt_range": m.jnt_range.tolist(), "nq": m.nq, "nv": m.nv, "nu": m.nu,
        "stat_meaninertia": m.stat.meaninertia, "stat_meanmass": m.stat.meanmass, "stat_extent": m.stat.extent,
    }


def _place(sim, ball):
    qpos = sim.qpos.clone()
    b = sim.index.ball_qpos.start
    qpos[:, b : b + 3] = torch.tensor(ball, dtype=torch.float32)
    sim.write_state(torch.ones(sim.num_worlds, dtype=torch.bool), qpos, torch.zeros_like(sim.qvel))
    sim.forward()


def training_depth(model: mujoco.MjModel) -> list[list[list[float]]]:
    """The training renderer's masked depth (m), 64 × 36, one frame per ``BALLS`` entry."""
    from conftest import cpu_config

    from pacman_rl.envs.perception import DepthCamera
    from pacman_rl.sim.batched import BatchedSim

    cfg = cpu_config(1, "env.camera.supersample=4", "env.camera.randomize=false", "env.perception=fixed_camera")
    sim = BatchedSim(model, 1, "cpu", graphs=False)
    sim.set_ball_radius(torch.ones(1, dtype=torch.bool), torch.full((1,), 0.1))
    cam = DepthCamera(sim, cfg.env.camera)
    frames = []
    for ball in BALLS:
        _place(sim, ball)
        frames.append(cam.render_full()[0].clone().tolist())
    return frames


def deploy_depth(model: mujoco.MjModel) -> list[list[list[float]]]:
    """The CPU MuJoCo robot's ray-cast head camera (the deploy backend's), 64 × 36, per ``BALLS`` entry."""
    from pacman_rl.deploy.mujoco_backend import MujocoBackend

    robot = MujocoBackend()
    robot.model, robot.data = model, mujoco.MjData(model)
    model.geom_size[robot.index.ball_geom, 0] = 0.1  # the training frames' radius
    b = robot.index.ball_qpos.start
    frames = []
    for ball in BALLS:
        robot.reset()
        robot.data.qpos[b : b + 3] = ball
        mujoco.mj_forward(robot.model, robot.data)
        depth, mask = robot.camera()
        frames.append(np.where(mask, depth, 5.0).tolist())
    return frames


def fingerprint(model=None, gimbal_model=None) -> dict:
    model = model or build_model()
    gimbal_model = gimbal_model or build_model(gimbal=True)
    return {"physics": physics_fingerprint(model), "physics_gimbal": physics_fingerprint(gimbal_model),
            "training_depth": training_depth(model), "deploy_depth": deploy_depth(model)}


def _assert_close(got, want, what: str, atol: float = 1e-9) -> None:
    for key in want:
        a, b = np.asarray(got[key], dtype=np.float64), np.asarray(want[key], dtype=np.float64)
        assert a.shape == b.shape, f"{what}: {key} has shape {a.shape}, recorded {b.shape}"
        np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=f"{what}: {key}")


@pytest.fixture(scope="module")
def recorded():
    return json.loads(FINGERPRINT.read_text())


def test_physics_matches_the_upstream_meshes_model(recorded):
    """Collision geometry, masses, inertias and joints equal those of the full-resolution model."""
    _assert_close(physics_fingerprint(build_model()), recorded["physics"], "scene")
    _assert_close(physics_fingerprint(build_model(gimbal=True)), recorded["physics_gimbal"], "gimbal scene")


def test_physics_does_not_read_the_visual_meshes():
    """Removing every visual mesh leaves the dynamics' inputs as they are."""
    _assert_close(physics_fingerprint(_visual_free(False)), physics_fingerprint(build_model()), "visual-free scene")


def test_depth_the_policy_sees_is_unchanged(recorded):
    """Training renderer and deploy camera give the recorded frames (upstream meshes), and the
    same frames without any visual mesh (the ball is in view in each recorded frame)."""
    train, deploy = training_depth(build_model()), deploy_depth(build_model())
    for got, name in ((train, "training_depth"), (deploy, "deploy_depth")):
        want = np.asarray(recorded[name])
        np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-6, err_msg=name)
        assert all((np.asarray(f) < 4.9).sum() >= 2 for f in want), f"{name}: a recorded frame has no ball"
    np.testing.assert_allclose(np.asarray(training_depth(_visual_free(False))), np.asarray(train), rtol=0, atol=0)


def test_tracked_tree_stays_small():
    """``git ls-files`` adds up to less than ``TREE_LIMIT_BYTES`` (skipped outside a git checkout)."""
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=PROJECT_ROOT, capture_output=True, check=True,
                               timeout=30).stdout.decode().split("\0")
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout")
    files = [PROJECT_ROOT / n for n in names if n and (PROJECT_ROOT / n).is_file()]
    total = sum(f.stat().st_size for f in files)
    biggest = sorted(files, key=lambda f: f.stat().st_size)[-3:]
    assert total < TREE_LIMIT_BYTES, (f"tracked tree {total / 1e6:.1f} MB ≥ {TREE_LIMIT_BYTES / 1e6:.0f} MB; "
                                      f"largest: {', '.join(str(f.relative_to(PROJECT_ROOT)) for f in biggest)}")


if __name__ == "__main__" and "--write" in sys.argv:
    sys.path.insert(0, str(Path(__file__).parent))
    FINGERPRINT.write_text(json.dumps(fingerprint(), separators=(",", ":")))
    print(f"wrote {FINGERPRINT} ({FINGERPRINT.stat().st_size / 1e3:.0f} kB)")
