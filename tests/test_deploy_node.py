"""Deploy-side perception, segmentation, observation assembly and the G1 hardware adapter (CPU, fast).

Images are synthetic: a 672 × 376 depth image (ZED-like) or the 64 × 36 frame of training's
supersample = 4 path; balls are discs at a known range seen through the policy's 54° pinhole.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
import torch

from pacman_rl.config import load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.deploy.observation import ObservationBuilder
from pacman_rl.deploy.perception_node import GateConfig, PerceptionNode
from pacman_rl.deploy.segmenter import ColorSegmenter, LearnedTrackerAdapter
from pacman_rl.deploy.unitree import (
    HG_MOTOR_SLOTS,
    CommandError,
    G1LowLevel,
    SDKMissingError,
    crc32_mpeg2,
    unitree_crc32,
)
from pacman_rl.envs.observations import term_major_permutation
from pacman_rl.envs.perception import FrameStack, normalize_depth, pool_low_percentile
from pacman_rl.robot import g1

W, H = 672, 376
DT = 1.0 / 60.0


def policy_meta(perception: str = "fixed_camera", supersample: int = 4) -> dict:
    """``policy.json`` as the exporter writes it, for a policy trained on the base config."""
    cfg = load_config("base.yaml", ["device=cpu", f"env.perception={perception}",
                                    f"env.camera.supersample={supersample}"])
    layout = actor_layout(cfg.env.history, perception, cfg.env.camera.frame_offsets)
    return policy_metadata(cfg, layout, max(s.stop for s in layout.values()), iterations=0)


@pytest.fixture(scope="module")
def meta() -> dict:
    return policy_meta()


def focal_px(meta_depth: dict, height: int) -> float:
    return (height / 2) / math.tan(math.radians(meta_depth["fovy"]) / 2)


def ball_image(meta_depth, range_m=2.0, radius=0.1, center=(W // 2, H // 2), shape=(H, W), far_value=np.nan):
    """(depth, mask): a sphere of ``radius`` whose front is ``range_m`` away, centred at pixel ``center``
    (u, v); background = ``far_value`` (no return), mask = the disc."""
    h, w = shape
    f = focal_px(meta_depth, h)
    r_px = radius / (range_m + radius) * f
    v, u = np.mgrid[0:h, 0:w]
    rho2 = ((u - center[0]) ** 2 + (v - center[1]) ** 2) / r_px**2
    mask = rho2 <= 1.0
    depth = np.full(shape, far_value, dtype=np.float32)
    depth[mask] = (range_m + radius - radius * np.sqrt(1.0 - rho2[mask])).astype(np.float32)
    return depth, mask


# ------------------------------------------------------------------------------- perception gates


def test_empty_and_missing_mask_give_all_far(meta):
    node = PerceptionNode(meta["depth"])
    depth, _ = ball_image(meta["depth"])
    for i, mask in enumerate([np.zeros((H, W), bool), None]):
        frame, rep = node.process(depth, mask, stamp=i * DT, now=i * DT)
        assert frame.shape == (9, 16) and frame.dtype == np.float32
        assert np.all(frame == 1.0)
        assert (rep.accepted, rep.reason, rep.ball_cells) == (False, "no_track", 0)


def test_tall_person_sized_mask_is_rejected(meta):
    node = PerceptionNode(meta["depth"])
    f = focal_px(meta["depth"], H)
    person_px = int(1.7 / 2.0 * f)  # 1.7 m tall at 2 m: ~313 px
    depth = np.full((H, W), 2.0, np.float32)
    mask = np.zeros((H, W), bool)
    mask[30:30 + person_px, 300:380] = True
    frame, rep = node.process(depth, mask, stamp=0.0, now=0.0)
    assert np.all(frame == 1.0)
    assert (rep.accepted, rep.reason) == (False, "too_tall")
    assert rep.mask_px_height == person_px
    assert rep.expected_px_height == pytest.approx(2 * 0.125 / 2.0 * f)
    assert rep.range_m == pytest.approx(2.0)


def test_ball_at_2m_is_accepted_and_lands_in_its_cell(meta):
    node = PerceptionNode(meta["depth"])
    # centre of cell (row 3, col 11) of the 16 × 9 frame
    u, v = (11 + 0.5) * W / 16, (3 + 0.5) * H / 9
    depth, mask = ball_image(meta["depth"], range_m=2.0, radius=0.1, center=(u, v))
    frame, rep = node.process(depth, mask, stamp=0.0, now=0.005)
    assert (rep.accepted, rep.reason, rep.stale) == (True, "ok", False)
    assert rep.mask_px_height <= rep.expected_px_height
    assert rep.mean_depth == pytest.approx(2.05, abs=0.03)
    assert np.unravel_index(np.argmin(frame), frame.shape) == (3, 11)
    assert frame[3, 11] == pytest.approx((2.0 - 0.1) / 4.9, abs=0.02)  # near side of the ball
    assert 1 <= rep.ball_cells <= 4
    ball = frame < 1.0
    assert np.all(frame[~ball] == 1.0) and np.all(np.abs(np.argwhere(ball) - [3, 11]).max(1) <= 1)


def test_nan_inf_and_nonpositive_depth_read_as_no_return(meta):
    node = PerceptionNode(meta["depth"])
    depth, mask = ball_image(meta["depth"])
    all_nan = np.where(mask, np.nan, depth).astype(np.float32)
    frame, rep = node.process(all_nan, mask, stamp=0.0, now=0.0)
    assert np.all(frame == 1.0) and (rep.accepted, rep.reason) == (False, "no_depth")
    # background of inf / 0 / −1 under a bloated mask, half the ball NaN: still a clean, finite ball
    bad = depth.copy()
    bad[~mask] = np.random.default_rng(0).choice([np.inf, -np.inf, 0.0, -1.0, np.nan], size=(~mask).sum())
    bad[mask & (np.arange(W)[None, :] < W // 2)] = np.nan
    frame, rep = node.process(bad, mask, stamp=DT, now=DT)
    assert rep.accepted and np.all(np.isfinite(frame)) and frame.min() < 0.5
    assert np.all((frame == 1.0) | (frame < 0.45))


def test_looming_gate_rejects_static_ball_and_accepts_an_approaching_one(meta):
    gates = GateConfig(looming=True)
    node = PerceptionNode(meta["depth"], gates)
    depth, mask = ball_image(meta["depth"], range_m=2.0)
    reasons = []
    for i in range(10):
        frame, rep = node.process(depth, mask, stamp=i * DT, now=i * DT)
        assert np.all(frame == 1.0) and not rep.accepted
        reasons.append(rep.reason)
    assert reasons[:2] == ["looming_pending"] * 2 and set(reasons[2:]) == {"not_looming"}
    assert abs(rep.closing_speed) < 1e-6

    node.reset()
    speed = 6.0  # m/s, a thrown ball
    accepted = []
    for i in range(8):
        depth, mask = ball_image(meta["depth"], range_m=3.0 - speed * i * DT)
        frame, rep = node.process(depth, mask, stamp=i * DT, now=i * DT)
        accepted.append(rep.accepted)
        if rep.accepted:
            assert rep.closing_speed == pytest.approx(speed, rel=0.05) and frame.min() < 1.0
    assert accepted == [False, False] + [True] * 6  # looming_min_frames = 3


def test_wrong_shaped_mask_raises_one_clear_line(meta):
    node = PerceptionNode(meta["depth"])
    depth, _ = ball_image(meta["depth"])
    with pytest.raises(ValueError, match=r"mask shape \(188, 336\) ≠ depth shape \(376, 672\)") as err:
        node.process(depth, np.zeros((188, 336), bool), stamp=0.0)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"depth image shape \(376, 672, 1\)"):
        node.process(depth[..., None], None, stamp=0.0)


def test_stale_stream_holds_then_blanks(meta):
    node = PerceptionNode(meta["depth"])
    depth, mask = ball_image(meta["depth"])
    fresh, rep = node.process(depth, mask, stamp=10.0, now=10.0)
    assert rep.accepted and fresh.min() < 1.0
    held, rep = node.process(depth, mask, stamp=10.0, now=10.25)  # 0.25 s old: hold
    assert (rep.stale, rep.reason, rep.accepted) == (True, "stale_hold", False)
    assert np.array_equal(held, fresh) and rep.age == pytest.approx(0.25)
    gone, rep = node.process(depth, mask, stamp=10.0, now=11.0)  # 1 s old: past stale_far_after
    assert (rep.stale, rep.reason) == (True, "stale_far") and np.all(gone == 1.0)
    # a second stream that has been dead 1 s from its first frame never shows a ball
    frame, rep = PerceptionNode(meta["depth"]).process(depth, mask, stamp=0.0, now=1.0)
    assert rep.stale and np.all(frame == 1.0)
    # holding forever (SPEC §11's literal reading) is one setting away
    node = PerceptionNode(meta["depth"], GateConfig(stale_far_after=None))
    fresh, _ = node.process(depth, mask, stamp=0.0, now=0.0)
    held, rep = node.process(depth, mask, stamp=0.0, now=1.0)
    assert rep.reason == "stale_hold" and np.array_equal(held, fresh)


def test_pooling_matches_training_bit_exact_on_a_64x36_frame(meta):
    rng = np.random.default_rng(1)
    m = meta["depth"]
    assert m["supersample"] == 4
    depth, mask = ball_image(m, range_m=1.5, radius=0.12, center=(40.3, 14.7), shape=(36, 64),
                             far_value=7.0)
    depth[mask] += rng.normal(0, 0.01, mask.sum()).astype(np.float32)
    mask[15, 45] = True  # one flying pixel inside the ball's rows: pooling removes it
    depth[15, 45] = 1.0
    frame, rep = PerceptionNode(m).process(depth, mask, stamp=0.0)
    assert rep.accepted
    masked = torch.from_numpy(np.where(mask, depth, np.float32(m["far"])).astype(np.float32)).unsqueeze(0)
    expected = normalize_depth(pool_low_percentile(masked, 4, m["pool_percentile"]), m["near"], m["far"])[0]
    assert np.array_equal(frame, expected.numpy())
    assert frame[3, 11] == 1.0  # the flying pixel's cell
    # a 2× finer image of the same scene pools to the same frame (INTER_AREA path, ball-only means)
    fine_depth, fine_mask = np.kron(depth, np.ones((2, 2), np.float32)), np.kron(mask, np.ones((2, 2), bool))
    frame2, _ = PerceptionNode(m).process(fine_depth, fine_mask, stamp=0.0)
    np.testing.assert_allclose(frame2, frame, atol=1e-6)
    # a supersample = 1 policy still pools on hardware (default factor 4)
    assert PerceptionNode({**m, "supersample": 1}).factor == 4


def test_the_numpy_pooling_and_normalising_equal_trainings_torch_ones():
    """The node pools one frame with numpy (no torch call per step): the same float32 values as the
    training env's torch path, ties, far pixels and readings under the near plane included."""
    rng = np.random.default_rng(3)
    for factor in (2, 4, 8):
        for percentile in (0.05, 0.1, 0.5, 1.0):
            depth = rng.uniform(0.0, 6.0, (3, 9 * factor, 16 * factor)).astype(np.float32)
            depth[rng.random(depth.shape) < 0.4] = 5.0  # far: many ties in a block
            depth[rng.random(depth.shape) < 0.05] = 0.05  # under the near plane: no return
            ours = normalize_depth(pool_low_percentile(depth, factor, percentile), 0.1, 5.0)
            theirs = normalize_depth(pool_low_percentile(torch.from_numpy(depth), factor, percentile), 0.1, 5.0)
            assert isinstance(ours, np.ndarray) and ours.dtype == np.float32 and ours.shape == (3, 9, 16)
            assert np.array_equal(ours, theirs.numpy()), (factor, percentile)


# ------------------------------------------------------------------------------- colour segmenter


def cluttered_scene(ball_rgb=None, ball_center=(210, 120), ball_r=22, seed=0):
    """(rgb, depth, ball disc): grey noisy room at 4 m, a blue box, a green blob at 3 m, orange and
    green speckle, and optionally a ball of ``ball_rgb`` at 2 m."""
    rng = np.random.default_rng(seed)
    h, w = 240, 320
    rgb = (120 + rng.normal(0, 8, (h, w, 3))).clip(0, 255).astype(np.uint8)
    depth = np.full((h, w), 4.0, np.float32)
    rgb[20:80, 20:90] = (30, 60, 220)  # blue box
    v, u = np.mgrid[0:h, 0:w]
    blob = (u - 60) ** 2 / 30**2 + (v - 180) ** 2 / 18**2 <= 1.0
    rgb[blob], depth[blob] = (40, 190, 50), 3.0  # green blob
    speck = rng.random((h, w)) < 0.003
    rgb[speck] = rng.choice([(255, 120, 0), (40, 190, 50)], size=speck.sum())  # isolated pixels
    disc = (u - ball_center[0]) ** 2 + (v - ball_center[1]) ** 2 <= ball_r**2
    if ball_rgb is not None:
        shade = (0.85 + 0.15 * rng.random((disc.sum(), 1)))
        rgb[disc] = (np.array(ball_rgb) * shade).astype(np.uint8)
        depth[disc] = 2.0
    return rgb, depth, disc


def iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_color_segmenter_finds_orange_ball_in_clutter_and_nothing_without_it():
    seg = ColorSegmenter(("orange",))
    rgb, depth, disc = cluttered_scene(ball_rgb=(255, 120, 0))
    mask = seg(rgb, depth)
    assert mask.dtype == np.bool_ and mask.shape == depth.shape
    assert iou(mask, disc) > 0.9 and (mask & ~disc).sum() == 0
    rgb, depth, _ = cluttered_scene(ball_rgb=None)
    assert not seg(rgb, depth).any()


def test_color_segmenter_green_preset_and_depth_consistency():
    rgb, depth, disc = cluttered_scene(ball_rgb=(40, 200, 40), ball_center=(240, 80), ball_r=26)
    mask = ColorSegmenter(("green",))(rgb, depth)  # the ball (2121 px) outsizes the green blob (1677 px)
    assert iou(mask, disc) > 0.9 and (mask & ~disc).sum() == 0
    assert not ColorSegmenter(("orange",))(rgb, depth).any()  # orange speckle alone is no ball
    # edge pixels reading the background (4 m) behind the ball are dropped from the mask
    v, u = np.mgrid[0:240, 0:320]
    rim = disc & ((u - 240) ** 2 + (v - 80) ** 2 >= 22**2)
    depth[rim] = 4.0
    mask = ColorSegmenter(("green",))(rgb, depth)
    assert not (mask & rim).any() and iou(mask, disc & ~rim) > 0.9
    # an orange + green segmenter still takes one blob: the largest
    rgb2, depth2, disc2 = cluttered_scene(ball_rgb=(255, 120, 0), ball_r=40)
    assert iou(ColorSegmenter(("orange", "green"))(rgb2, depth2), disc2) > 0.9


def test_learned_tracker_adapter_validates_and_binarises():
    rgb, depth, disc = cluttered_scene(ball_rgb=(255, 120, 0))
    probs = LearnedTrackerAdapter(lambda im, d: disc.astype(np.float32) * 0.9)
    assert np.array_equal(probs(rgb, depth), disc)
    assert np.array_equal(LearnedTrackerAdapter(lambda im, d: torch.from_numpy(disc))(rgb, depth), disc)
    assert not LearnedTrackerAdapter(lambda im, d: None)(rgb, depth).any()
    with pytest.raises(ValueError, match=r"mask shape \(1, 240, 320\), expected \(240, 320\)"):
        LearnedTrackerAdapter(lambda im, d: disc[None])(rgb, depth)
    with pytest.raises(ValueError, match="uint8"):
        probs(rgb.astype(np.float32), depth)


# ------------------------------------------------------------------------------- observation builder


def distinct_terms(builder: ObservationBuilder, step: int) -> dict[str, np.ndarray]:
    """Term k at step t: 1000·(k+1) + 10·t + 0.001·i for element i."""
    terms = {}
    for k, (name, dim) in enumerate({**builder.history_terms, **builder.oracle_terms}.items()):
        terms[name] = 1000.0 * (k + 1) + 10.0 * step + 0.001 * np.arange(dim)
    return terms


@pytest.mark.parametrize("perception", ["fixed_camera", "gimbal", "state"])
def test_observation_builder_term_major_history_and_depth_ring(perception):
    meta = policy_meta(perception)
    b = ObservationBuilder(meta)
    hist, steps = meta["history"], 25
    names = [n for n, _ in b.history_terms.items()]
    assert names[:6] == ["base_ang_vel", "projected_gravity", "command", "joint_pos", "joint_vel", "last_action"]
    assert ("gimbal_angle" in names) == (perception == "gimbal")
    stack = FrameStack(1, tuple(meta["frame_offsets"]), 144, "cpu")
    frames_major = []
    for t in range(steps):
        terms = distinct_terms(b, t)
        depth = np.full((9, 16), t / 100.0, np.float32)
        depth[t % 9, t % 16] = 0.5  # row-major order check
        obs = b.reset(terms, depth) if t == 0 else b.push(terms, depth)
        assert obs.shape == (meta["obs_dim"],) and obs.dtype == np.float32
        for name, dim in b.history_terms.items():
            s = meta["layout"][name]
            for f in range(hist):  # frame f: oldest → newest; before step hist−1 the reset frame repeats
                src = max(t - (hist - 1 - f), 0)
                want = np.float32(distinct_terms(b, src)[name])
                got = obs[s["start"] + f * dim: s["start"] + (f + 1) * dim]
                assert np.array_equal(got, want), (name, t, f)
        for name in b.oracle_terms:
            s = meta["layout"][name]
            assert np.array_equal(obs[s["start"]: s["start"] + s["dim"]], np.float32(terms[name]))
        if b.uses_depth:
            s = meta["layout"]["depth"]
            stack.push(torch.from_numpy(depth.reshape(1, -1)), torch.tensor([t == 0]))
            assert np.array_equal(obs[s["start"]:], stack.stacked()[0].numpy()), t
            newest = obs[s["start"]: s["start"] + 144].reshape(9, 16)
            assert np.array_equal(newest, depth)
        # training's own frame-major → term-major permutation gives the same proprio block
        frames_major.append(np.concatenate([np.float32(terms[n]) for n in names]))
        window = [frames_major[max(len(frames_major) - hist + f, 0)] for f in range(hist)]
        perm = term_major_permutation(tuple(b.history_terms.items()), hist).numpy()
        proprio_len = sum(d for d in b.history_terms.values()) * hist
        assert np.array_equal(obs[:proprio_len], np.concatenate(window)[perm])


def test_observation_builder_rejects_mismatches(meta):
    with pytest.raises(ValueError, match=r"obs_dim is 961 but the layout implies 960"):
        ObservationBuilder({**meta, "obs_dim": meta["obs_dim"] + 1})
    b = ObservationBuilder(meta)
    terms = distinct_terms(b, 0)
    depth = np.ones((9, 16), np.float32)
    with pytest.raises(ValueError, match=r"'joint_pos': shape \(28,\), expected \(29,\)"):
        b.reset({**terms, "joint_pos": np.zeros(28)}, depth)
    with pytest.raises(ValueError, match=r"missing \['command'\]"):
        b.reset({k: v for k, v in terms.items() if k != "command"}, depth)
    with pytest.raises(ValueError, match=r"depth frame: shape \(16, 9\)"):
        b.reset(terms, depth.T)
    with pytest.raises(ValueError, match="non-finite"):
        b.reset({**terms, "joint_vel": np.full(29, np.nan)}, depth)
    obs = b.reset({k: torch.as_tensor(v) for k, v in terms.items()}, torch.ones(144))
    assert obs.shape == (960,)


# ------------------------------------------------------------------------------- G1 hardware adapter


def sdk_crc_bitwise(packed: bytes) -> int:
    """A line-by-line transcription of unitree_sdk2py's ``__Crc32`` over ``__Trans(packed)``."""
    n = (len(packed) >> 2) - 1
    data = [packed[i * 4] | packed[i * 4 + 1] << 8 | packed[i * 4 + 2] << 16 | packed[i * 4 + 3] << 24
            for i in range(n)]
    crc, poly = 0xFFFFFFFF, 0x04C11DB7
    for current in data:
        bit = 1 << 31
        for _ in range(32):
            crc = ((crc << 1) & 0xFFFFFFFF) ^ poly if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
            if current & bit:
                crc ^= poly
            bit >>= 1
    return crc


@pytest.fixture(scope="module")
def robot(meta, index):
    return G1LowLevel(meta, dry_run=True, joint_range=index.joint_range)


def test_dry_run_packs_and_validates_all_29_joints(robot, meta, index):
    q = g1.DEFAULT_JOINT_POS + 0.05
    cmd = robot.build_command(q)
    assert len(cmd.motor_cmd) == HG_MOTOR_SLOTS
    for i, m in enumerate(cmd.motor_cmd[:29]):
        assert (m.mode, m.dq, m.tau) == (1, 0.0, 0.0)
        assert m.q == np.float32(q[i]) and m.kp == np.float32(meta["kp"][i]) and m.kd == np.float32(meta["kd"][i])
    assert all(m.mode == 0 and m.kp == 0 for m in cmd.motor_cmd[29:])
    packed = cmd.pack()
    assert len(packed) == 1004 and struct.unpack_from("<I", packed, 1000)[0] == cmd.crc
    assert cmd.crc == sdk_crc_bitwise(packed) == unitree_crc32(packed)
    assert crc32_mpeg2(b"123456789") == 0x0376E6E7
    robot.validate(cmd)
    robot.send_targets(q)
    assert robot.last_command.crc == cmd.crc
    np.testing.assert_allclose(robot.read_state().q, q, atol=1e-6)
    # a packet altered after its CRC, or with gains above the actuator table, fails validation
    cmd.motor_cmd[3].q += 0.01
    with pytest.raises(CommandError, match="crc"):
        robot.validate(cmd)
    with pytest.raises(CommandError, match=r"kp of left_hip_pitch_joint is 200, allowed \[0, 99\.1"):
        robot.build_command(q, kp=np.r_[200.0, g1.KP[1:]])
    # joint limits come from the scene model by default
    assert np.array_equal(G1LowLevel(meta).joint_range, index.joint_range)


@pytest.mark.parametrize("q, message", [
    (np.r_[np.nan, g1.DEFAULT_JOINT_POS[1:]], r"q_target of left_hip_pitch_joint is nan \(not finite\)"),
    (np.r_[g1.DEFAULT_JOINT_POS[:3], 3.5, g1.DEFAULT_JOINT_POS[4:]],
     r"q_target of left_knee_joint is 3\.5000 rad, outside its limits \[-0\.0873, 2\.8798\]"),
    (g1.DEFAULT_JOINT_POS[:28], r"q_target: 28 values, expected 29"),
])
def test_dry_run_rejects_bad_targets_with_one_line(robot, q, message):
    before = len(robot.sent)
    with pytest.raises(CommandError, match=message) as err:
        robot.send_targets(q)
    assert "\n" not in str(err.value) and len(robot.sent) == before


def test_real_backend_without_sdk_is_one_line(meta, index):
    try:
        import unitree_sdk2py  # noqa: F401
        pytest.skip("unitree_sdk2py is installed")
    except ImportError:
        pass
    with pytest.raises(SDKMissingError, match="needs unitree_sdk2py") as err:
        G1LowLevel(meta, dry_run=False, joint_range=index.joint_range)
    assert "\n" not in str(err.value) and err.value.__cause__ is None
