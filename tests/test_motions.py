"""Motion clips: the committed reference set, the clip format and importers, and the AMP features.

The tests read the committed clips in motions/ and regenerate only one of them (the generator's
determinism check); ``python scripts/make_motions.py`` remakes the whole set.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from pacman_rl import PROJECT_ROOT
from pacman_rl.motions.clip import (
    ClipError,
    MotionClip,
    quat_from_euler_xyz,
    quat_mul,
    robot_body_names,
)
from pacman_rl.motions.features import (
    MOTION_DIR,
    MotionLibrary,
    amp_body_ids,
    amp_feature_dim,
    amp_features,
    clip_features,
    clip_transitions,
)
from pacman_rl.motions.generate import CLIPS, generate_clip
from pacman_rl.motions.importers import load_csv
from pacman_rl.motions.plausibility import check_clip
from pacman_rl.robot import g1

KINDS = ("stand_sway", "crouch", "duck", "lean_left", "lean_right", "sidestep_left", "sidestep_right",
         "leap_left", "leap_right", "step_back")
REGENERATED = "duck"  # the clip the determinism test rebuilds (one of the shortest)


@pytest.fixture(scope="module")
def clips() -> dict[str, MotionClip]:
    return {f.stem: MotionClip.load(f) for f in sorted(MOTION_DIR.glob("*.npz"))}


def _smooth_clip(fps: float, frames: int) -> MotionClip:
    """A synthetic clip: default pose plus slow sinusoids on every joint, base turning at 0.3 rad/s."""
    t = np.arange(frames) / fps
    joints = g1.DEFAULT_JOINT_POS + 0.2 * np.sin(2 * np.pi * 0.5 * t[:, None] + np.arange(g1.NUM_JOINTS))
    yaw = 0.3 * t
    root_quat = np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], axis=-1)
    root_pos = np.stack([0.1 * t, 0.05 * np.sin(t), 0.75 + 0 * t], axis=-1)
    return MotionClip.from_joint_trajectory(fps, root_pos, root_quat, joints, name="smooth")


# ---------------------------------------------------------------------------- the reference set


def test_reference_set_is_complete(clips):
    assert set(KINDS) <= set(clips), f"missing clips: {set(KINDS) - set(clips)}"
    assert {s.name for s in CLIPS} == set(KINDS)
    assert all(c.fps == 50.0 for c in clips.values())
    total = sum(c.duration for c in clips.values())
    print(f"total {total:.1f} s in {len(clips)} clips")
    assert total >= 100.0
    assert sum(f.stat().st_size for f in MOTION_DIR.glob("*.npz")) < 5e6
    for png in (MOTION_DIR / "previews").glob("*.png"):
        assert png.stat().st_size < 300e3, png


@pytest.mark.parametrize("name", KINDS)
def test_clip_is_plausible(clips, name):
    report = check_clip(clips[name])
    print(report.row())
    assert report.passed, report.failures()


def test_regenerated_clip_is_bit_identical():
    fresh = generate_clip(REGENERATED).arrays()
    with np.load(MOTION_DIR / f"{REGENERATED}.npz") as committed:
        assert set(committed.files) == set(fresh)
        for key, value in fresh.items():
            stored = committed[key]
            assert stored.dtype == value.dtype and stored.shape == value.shape, key
            assert np.array_equal(stored, value), f"{key} differs from the committed clip"


def test_make_motions_leaves_an_unchanged_clip_as_it_is(tmp_path):
    """``scripts/make_motions.py`` over a clip whose arrays it would make again: the file (bytes,
    so git sees no change) and its preview stay as they were. The committed clips hold signed zeros
    (−0.0) where a rerun on another machine makes +0.0: equal values, other bytes."""
    import shutil

    out = tmp_path / "motions"
    (out / "previews").mkdir(parents=True)
    shutil.copy(MOTION_DIR / f"{REGENERATED}.npz", out)
    (out / "previews" / f"{REGENERATED}.png").write_bytes(b"the preview")
    before = (out / f"{REGENERATED}.npz").read_bytes()
    proc = subprocess.run([sys.executable, str(PROJECT_ROOT / "scripts" / "make_motions.py"), "--only", REGENERATED,
                           "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "unchanged" in proc.stdout and "(1 unchanged on disk, left as they are)" in proc.stdout, proc.stdout
    assert (out / f"{REGENERATED}.npz").read_bytes() == before
    assert (out / "previews" / f"{REGENERATED}.png").read_bytes() == b"the preview"


def test_forward_kinematics_reproduces_stored_bodies(clips):
    for name in ("stand_sway", "leap_left", "step_back"):
        clip = clips[name]
        fk = clip.with_forward_kinematics()
        np.testing.assert_allclose(fk.body_pos_w, clip.body_pos_w, atol=2e-5, err_msg=name)
        sign_free = np.minimum(np.abs(fk.body_quat_w - clip.body_quat_w), np.abs(fk.body_quat_w + clip.body_quat_w))
        assert sign_free.max() < 2e-5, name
        np.testing.assert_allclose(clip.body_pos_w[:, 0], clip.root_pos)  # body 0 is the pelvis, the root


def test_stored_velocities_are_finite_differences(clips):
    clip = clips["lean_left"]
    fd = clip.with_finite_difference_velocities()
    np.testing.assert_allclose(fd.joint_vel, clip.joint_vel, atol=2e-3)
    np.testing.assert_allclose(fd.body_lin_vel_w, clip.body_lin_vel_w, atol=2e-3)
    np.testing.assert_allclose(fd.body_ang_vel_w, clip.body_ang_vel_w, atol=2e-3)


def test_clip_velocities_mean_what_the_simulator_reports(clips):
    """Body velocities from MuJoCo's cvel (as the environment computes them) match the clip's at a frame."""
    import mujoco

    from pacman_rl.motions.clip import robot_index, robot_model

    m, ix = robot_model(), robot_index()
    d = mujoco.MjData(m)
    clip = clips["sidestep_left"]
    for t in (40, 60, 75):  # weight shift, lead foot lifting, swing
        qpos = [m.qpos0.copy() for _ in range(3)]
        for q, i in zip(qpos, (t - 1, t, t + 1)):
            q[ix.root_qpos] = np.concatenate([clip.root_pos[i], clip.root_quat[i]])
            q[ix.joint_qpos] = clip.joint_pos[i]
        qvel = np.zeros(m.nv)
        mujoco.mj_differentiatePos(m, qvel, 2 * clip.dt, qpos[0], qpos[2])  # central difference
        d.qpos[:], d.qvel[:] = qpos[1], qvel
        mujoco.mj_forward(m, d)
        b = ix.robot_bodies
        cvel = d.cvel[b]  # (B, 6) angular : linear at the robot's subtree com
        lin = cvel[:, 3:] + np.cross(cvel[:, :3], d.xpos[b] - d.subtree_com[ix.root_body])
        # two O(dt²) differences of the same motion agree to a few %; a convention slip (body frame,
        # com point instead of origin) would be off by the whole value
        np.testing.assert_allclose(cvel[:, :3], clip.body_ang_vel_w[t], rtol=0.05, atol=0.02, err_msg=str(t))
        np.testing.assert_allclose(lin, clip.body_lin_vel_w[t], rtol=0.05, atol=0.02, err_msg=str(t))


def test_finite_differences_match_analytic_velocities():
    clip = _smooth_clip(50.0, 101)
    t = np.arange(101) / 50.0
    analytic = 0.2 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t[:, None] + np.arange(g1.NUM_JOINTS))
    np.testing.assert_allclose(clip.joint_vel[1:-1], analytic[1:-1], atol=1e-3)
    np.testing.assert_allclose(clip.body_ang_vel_w[:, 0], np.tile([0.0, 0.0, 0.3], (101, 1)), atol=1e-9)
    np.testing.assert_allclose(clip.body_lin_vel_w[1:-1, 0, 0], 0.1, atol=1e-9)


def test_resample_to_control_rate():
    src = _smooth_clip(30.0, 31)  # 1 s at 30 fps
    out = src.resample(50.0)
    assert out.fps == 50.0 and out.num_frames == 51
    np.testing.assert_allclose(out.joint_pos[0], src.joint_pos[0])
    np.testing.assert_allclose(out.joint_pos[-1], src.joint_pos[-1])
    np.testing.assert_allclose(out.root_pos[-1], src.root_pos[-1])
    t_src, t_out = np.arange(31) / 30.0, np.arange(51) / 50.0
    for j in range(g1.NUM_JOINTS):  # linear between source frames
        np.testing.assert_allclose(out.joint_pos[:, j], np.interp(t_out, t_src, src.joint_pos[:, j]), atol=1e-12)
    yaw = 2 * np.arctan2(out.root_quat[:, 3], out.root_quat[:, 0])  # slerp of a pure yaw: linear in angle
    np.testing.assert_allclose(yaw, 0.3 * t_out, atol=1e-12)


# ---------------------------------------------------------------------------- importers


def _write(path, rows):
    np.savetxt(path, rows, delimiter=",", fmt="%.10f")
    return path


def test_csv_importers_recover_the_clip(clips, tmp_path):
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    clip = clips["leap_left"]
    q_xyzw = clip.root_quat[:, [1, 2, 3, 0]]
    xyzw = _write(tmp_path / "xyzw.csv", np.concatenate([clip.root_pos, q_xyzw, clip.joint_pos], axis=1))
    euler_deg = rotation.from_quat(q_xyzw).as_euler("xyz", degrees=True)  # extrinsic x, y, z
    g1deg = _write(tmp_path / "g1deg.csv",
                   np.concatenate([100 * clip.root_pos, euler_deg, np.degrees(clip.joint_pos)], axis=1))
    for path, fmt in ((xyzw, "xyzw"), (g1deg, "g1deg")):
        got = load_csv(path, fmt, fps=clip.fps)
        assert got.num_frames == clip.num_frames and got.fps == clip.fps
        np.testing.assert_allclose(got.joint_pos, clip.joint_pos, atol=1e-5, err_msg=fmt)
        np.testing.assert_allclose(got.root_pos, clip.root_pos, atol=1e-5, err_msg=fmt)
        same = np.minimum(np.abs(got.root_quat - clip.root_quat), np.abs(got.root_quat + clip.root_quat))
        assert same.max() < 1e-5, fmt
        np.testing.assert_allclose(got.body_pos_w, clip.body_pos_w, atol=3e-5, err_msg=fmt)  # FK of the same pose


def test_euler_convention_matches_scipy():
    rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    angles = np.array([[0.3, -0.4, 2.0], [-1.0, 0.2, -2.5]])
    for ours, theirs in ((False, "xyz"), (True, "XYZ")):
        q = quat_from_euler_xyz(angles, intrinsic=ours)
        ref = rotation.from_euler(theirs, angles).as_quat()[:, [3, 0, 1, 2]]
        assert np.minimum(np.abs(q - ref), np.abs(q + ref)).max() < 1e-12


def _motions_cli(capsys, *args):
    """``python -m pacman_rl.motions ARGS`` in this process: (exit code, stdout, stderr)."""
    from pacman_rl.motions.__main__ import main

    capsys.readouterr()
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_import_cli(clips, tmp_path, capsys):
    clip = clips["duck"]
    csv = _write(tmp_path / "duck.csv", np.concatenate(
        [clip.root_pos, clip.root_quat[:, [1, 2, 3, 0]], clip.joint_pos], axis=1)[::5])
    out = tmp_path / "duck_import.npz"
    code, _, err = _motions_cli(capsys, "import", csv, "--format", "xyzw", "--fps", "10", "--resample", "50",
                                "--out", out)
    assert code == 0, err
    imported = MotionClip.load(out)
    assert imported.fps == 50.0 and imported.num_frames == 5 * (len(clip.joint_pos[::5]) - 1) + 1

    bad = tmp_path / "bad.csv"
    bad.write_text("0.0, 1.0, 2.0\n0.0, 1.0, 2.0\n")
    code, _, err = _motions_cli(capsys, "import", bad, "--format", "g1deg", "--out", tmp_path / "x.npz")
    assert code == 2
    assert err.count("\n") == 1 and "bad.csv" in err and "35" in err


def test_check_cli_passes_the_reference_set(capsys, monkeypatch):
    monkeypatch.chdir(PROJECT_ROOT)  # as the command runs from the project's root
    code, out, err = _motions_cli(capsys, "check")
    assert code == 0, err
    assert all(name in out for name in KINDS)


# ---------------------------------------------------------------------------- minimal and malformed files


def test_minimal_file_is_completed_by_fk_and_finite_differences(clips, tmp_path):
    clip = clips["crouch"]
    path = tmp_path / "minimal.npz"
    np.savez(path, fps=np.float64(50.0), joint_pos=clip.joint_pos, root_pos=clip.root_pos, root_quat=clip.root_quat)
    got = MotionClip.load(path)
    np.testing.assert_allclose(got.body_pos_w, clip.body_pos_w, atol=2e-5)
    np.testing.assert_allclose(got.joint_vel, clip.joint_vel, atol=2e-3)
    np.testing.assert_allclose(got.body_lin_vel_w, clip.body_lin_vel_w, atol=2e-3)
    np.testing.assert_allclose(got.body_ang_vel_w, clip.body_ang_vel_w, atol=2e-3)


def _variants(arrays):
    n = len(arrays["joint_pos"])
    nan = arrays["joint_vel"].copy()
    nan[7, 3] = np.nan
    return {
        "missing": ({k: v for k, v in arrays.items() if k != "joint_pos"}, "joint_pos"),
        "shape": ({**arrays, "body_pos_w": arrays["body_pos_w"][:, :, :2]}, "body_pos_w"),
        "nan": ({**arrays, "joint_vel": nan}, "joint_vel"),
        "joints": ({**arrays, "joint_pos": arrays["joint_pos"][:, :28], "joint_vel": arrays["joint_vel"][:, :28]},
                   "joint_pos"),
        "quat": ({**arrays, "root_quat": 1.5 * arrays["root_quat"]}, "root_quat"),
        "fps": ({**arrays, "fps": np.array([0.0])}, "fps"),
        "frames": ({**arrays, "root_pos": arrays["root_pos"][: n - 1]}, "root_pos"),
    }


@pytest.mark.parametrize("case", ["missing", "shape", "nan", "joints", "quat", "fps", "frames"])
def test_malformed_clip_gives_one_clear_line(clips, tmp_path, case):
    arrays, field = _variants(clips["duck"].arrays())[case]
    path = tmp_path / f"broken_{case}.npz"
    np.savez(path, **arrays)
    with pytest.raises(ClipError) as info:
        MotionClip.load(path)
    message = str(info.value)
    print(message)
    assert isinstance(info.value, ValueError)
    assert "\n" not in message and str(path) in message and f"'{field}'" in message


def test_unreadable_file_gives_one_line(tmp_path):
    path = tmp_path / "not_a_clip.npz"
    path.write_text("hello")
    with pytest.raises(ClipError, match="not_a_clip.npz"):
        MotionClip.load(path)


# ---------------------------------------------------------------------------- AMP features


def _state(clip: MotionClip, frames) -> tuple[torch.Tensor, ...]:
    return tuple(torch.as_tensor(getattr(clip, k)[frames], dtype=torch.float64)
                 for k in ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"))


def test_amp_features_shape_and_layout(clips):
    key_ids, anchor = amp_body_ids(robot_body_names())
    assert len(key_ids) == 13 and robot_body_names()[anchor] == g1.TORSO_BODY
    pos, quat, lin, ang = _state(clips["crouch"], slice(0, 64))
    feats = amp_features(pos, quat, lin, ang, key_ids, anchor)
    assert feats.shape == (64, amp_feature_dim()) == (64, 199)
    k = len(key_ids)
    np.testing.assert_allclose(feats[:, 15 * k].numpy(), pos[:, anchor, 2].numpy())  # anchor height
    np.testing.assert_allclose(feats[:, 15 * k + 1:].norm(dim=-1).numpy(), 1.0, atol=1e-6)  # gravity direction


def test_amp_features_ignore_heading_and_horizontal_position(clips):
    key_ids, anchor = amp_body_ids(robot_body_names())
    pos, quat, lin, ang = _state(clips["sidestep_left"], slice(100, 132))
    yaw = 0.9
    rot = torch.tensor([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]],
                       dtype=torch.float64)
    q_yaw = torch.as_tensor(np.broadcast_to([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)], quat.shape).copy())
    moved = (pos @ rot.T + torch.tensor([1.3, -0.4, 0.0], dtype=torch.float64),
             torch.as_tensor(quat_mul(q_yaw.numpy(), quat.numpy())), lin @ rot.T, ang @ rot.T)
    a = amp_features(pos, quat, lin, ang, key_ids, anchor)
    b = amp_features(*moved, key_ids, anchor)
    torch.testing.assert_close(a, b, atol=1e-9, rtol=0)


def test_amp_features_see_a_single_key_body(clips):
    key_ids, anchor = amp_body_ids(robot_body_names())
    pos, quat, lin, ang = _state(clips["stand_sway"], slice(0, 4))
    which = g1.AMP_KEY_BODIES.index("left_wrist_yaw_link")
    moved = pos.clone()
    moved[:, key_ids[which], 0] += 0.05
    a = amp_features(pos, quat, lin, ang, key_ids, anchor)
    b = amp_features(moved, quat, lin, ang, key_ids, anchor)
    changed = (a - b).abs().amax(dim=0) > 1e-9
    assert changed.any()
    assert set(changed.nonzero().flatten().tolist()) <= set(range(3 * which, 3 * which + 3))  # only its position


def test_clip_transitions_pair_consecutive_frames(clips):
    clip = clips["lean_right"]
    pairs = clip_transitions(clip)
    f = amp_feature_dim()
    assert pairs.shape == (clip.num_frames - 1, 2 * f) and pairs.dtype == torch.float32
    torch.testing.assert_close(pairs[1:, :f], pairs[:-1, f:])
    torch.testing.assert_close(pairs[0, :f], clip_features(clip)[0])


def test_motion_library_samples_expert_pairs(clips, tmp_path):
    lib = MotionLibrary()
    assert lib.feature_dim == amp_feature_dim() and set(lib.names) == set(clips)
    assert lib.num_pairs == sum(c.num_frames - 1 for c in clips.values())
    first = lib.sample(256, torch.Generator().manual_seed(3))
    again = lib.sample(256, torch.Generator().manual_seed(3))
    assert first.shape == (256, 2 * lib.feature_dim) and torch.equal(first, again)
    assert torch.isfinite(first).all()

    _smooth_clip(30.0, 61).save(tmp_path / "smooth30.npz")  # resampled to the control rate on load
    small = MotionLibrary(tmp_path)
    assert small.clips[0].fps == 50.0 and small.num_pairs == 100
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no motion clips"):
        MotionLibrary(empty)
