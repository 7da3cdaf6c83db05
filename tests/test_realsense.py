"""The real-camera path: a D435i (as pyrealsense2's software device) or a recording of one → aligned
depth + RGB → ball segmentation → reprojection into the trained camera → the perception node.

Scenes are tiny inline MJCF (a floor, an orange ball, a blue box) ray cast by CPU MuJoCo
(``mujoco_backend.ray_cast_rgbd``) at a camera's intrinsics and mount; the reference is what the
training camera (54° vertical, 20° up at (0.08, 0, 0.45) on the torso, 64 × 36 pooled 4 × 4 to
16 × 9, i.e. ``supersample=4``) gives for the same scene. The geometry tests need no SDK; the
others skip, with the reason, where pyrealsense2 cannot be imported (it needs the system's
libusb-1.0).
"""

from __future__ import annotations

import json
import math
import threading
import time

import mujoco
import numpy as np
import pytest
import torch
from conftest import LinearPolicy

from pacman_rl.config import load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.deploy.mujoco_backend import MujocoBackend, mount_views, ray_cast_rgbd
from pacman_rl.deploy.perception_node import PerceptionNode
from pacman_rl.deploy.reprojection import (
    MOUNTS,
    NOMINAL_D435I_COLOR,
    NOMINAL_D435I_DEPTH,
    NOMINAL_D435I_DEPTH_TO_COLOR,
    NOMINAL_ZED_MINI_VGA,
    CameraMount,
    Pinhole,
    Reprojector,
    TrainedCamera,
    field_coverage,
)
from pacman_rl.robot import g1
from pacman_rl.sim.scene import BALL_GROUP, ROBOT_COLLISION_GROUP

try:
    import pyrealsense2  # noqa: F401

    RS_MISSING = None
except ImportError as err:  # no wheel for this platform, or no libusb-1.0 on the system
    RS_MISSING = f"pyrealsense2 not importable ({str(err).splitlines()[0]}): pip install -e '.[g1]' + libusb-1.0-0"
needs_rs = pytest.mark.skipif(RS_MISSING is not None, reason=RS_MISSING or "")

META = {"width": 16, "height": 9, "near": 0.1, "far": 5.0, "fovy": 54.0, "pitch": 20.0, "supersample": 4,
        "pool_percentile": 0.1}
"""``policy.json["depth"]`` of a policy trained with ``env.camera.supersample=4``."""
TOLERANCE = 0.01
"""The real path's 16 × 9 frame vs training's: the same ball cells, normalised depth within 0.01 (4.9 cm)."""
TEST_MOUNT = CameraMount("test", (0.06, 0.0175, 0.43), (0.03, -math.radians(15.0), math.radians(4.0)))
"""A D435i near the trained pose but not on it: 2 cm behind and 2 cm lower, 1.75 cm to the left,
pitched 15° up, yawed 4° left, rolled 1.7°."""
D435I_424 = (Pinhole.from_fov(424, 240, 87.0, 58.0), Pinhole.from_fov(424, 240, 69.4, 42.5))
"""A D435i's 424 × 240 modes (depth, RGB): the same fields as 848 × 480 at a quarter of the rays."""

SCENE = """<mujoco><worldbody>
  <geom name="floor" type="plane" size="20 20 0.1" rgba=".5 .5 .5 1"/>
  <geom name="box" type="box" pos="3.5 1.2 1.3" size=".3 .3 .3" rgba=".2 .3 .8 1"/>
  <body name="torso" pos="0 0 0.9"/>
  <body name="ball" pos="2 0 1.5"><freejoint/><geom name="ball" type="sphere" size="0.1" rgba="1 .45 .1 1"/></body>
</worldbody></mujoco>"""
"""The robot's torso link is a fixed body 0.9 m up (the G1's when standing), facing +x."""

BALLS = [((2.0, 0.0, 1.5), 0.1), ((1.5, 0.5, 1.2), 0.1), ((3.0, -0.6, 2.0), 0.075), ((2.5, 1.1, 1.6), 0.125)]
"""(position, radius) of balls in the trained camera's view: ahead, left and low, far right and high, far left."""


class Scene:
    def __init__(self):
        self.model = mujoco.MjModel.from_xml_string(SCENE)
        self.data = mujoco.MjData(self.model)
        self.ball = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
        self.torso = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "torso")
        self.trained = TrainedCamera.from_meta(META, 4)

    def place(self, pos, radius=0.1):
        self.data.qpos[:3] = pos
        self.model.geom_size[self.ball, 0] = radius
        mujoco.mj_forward(self.model, self.data)

    def views(self, mount, depth_pinhole, color_pinhole, depth_to_color=NOMINAL_D435I_DEPTH_TO_COLOR):
        return mount_views(self.model, self.data, self.torso, mount, depth_pinhole, color_pinhole, depth_to_color)

    def trained_frame(self) -> np.ndarray:
        """What training's camera gives: its 64 × 36 ball-masked depth, pooled by the node's bit-exact path."""
        mount = self.trained.mount
        rot = self.data.xmat[self.torso].reshape(3, 3)
        depth, _, geom = ray_cast_rgbd(self.model, self.data, self.data.xpos[self.torso] + rot @ np.array(mount.pos),
                                       rot @ mount.rotation(), self.trained.pinhole())
        return PerceptionNode(META).process(depth, geom == self.ball, 0.0, now=0.0)[0]


@pytest.fixture(scope="module")
def scene():
    return Scene()


def node_frame(image) -> tuple[np.ndarray, object]:
    depth, mask = image[0], image[1]
    return PerceptionNode(META).process(depth, mask, 1.0, now=1.0)


def assert_same_frame(real: np.ndarray, trained: np.ndarray) -> None:
    ball = trained < 1.0
    assert ball.any(), "the scene must show the ball to the trained camera"
    np.testing.assert_array_equal(real < 1.0, ball, err_msg="ball cells differ")
    assert np.abs(real - trained)[ball].max() <= TOLERANCE


# ------------------------------------------------------------------------------ geometry (no SDK)


def test_the_trained_camera_is_the_scenes_head_camera():
    """``TrainedCamera`` sits where sim/scene.py puts the head camera, and ``ray_cast_rgbd`` through it
    gives the MuJoCo backend's own head-camera depth and ball mask (the deploy contract's images)."""
    sim = MujocoBackend(image_size=(64, 36))
    m, d, cam = sim.model, sim.data, sim.index.camera
    trained = TrainedCamera.from_meta(META, 4)
    mount = trained.mount
    mj_optical = np.diag([1.0, -1.0, -1.0])  # MuJoCo's camera frame (x right, y up, looking along −z) → optical
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.cam_quat[cam])
    np.testing.assert_allclose(mount.pos, m.cam_pos[cam], atol=1e-12)
    np.testing.assert_allclose(mount.rotation(), rot.reshape(3, 3) @ mj_optical, atol=1e-9)
    assert trained.fovy_deg == pytest.approx(float(m.cam_fovy[cam]))
    b = sim.index.ball_qpos.start
    d.qpos[b : b + 3] = d.cam_xpos[cam] + d.cam_xmat[cam].reshape(3, 3) @ np.array([0.2, 0.1, -2.0])
    mujoco.mj_forward(m, d)
    depth, mask = sim.camera()
    groups = np.zeros(6, dtype=np.uint8)
    groups[[BALL_GROUP, ROBOT_COLLISION_GROUP]] = 1
    mine, _, geom = ray_cast_rgbd(m, d, d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3) @ mj_optical,
                                  trained.pinhole(), groups)
    assert mask.sum() > 10
    np.testing.assert_array_equal(geom == sim.index.ball_geom, mask)
    hit = geom >= 0
    np.testing.assert_allclose(mine[hit], depth[hit], rtol=1e-9)
    assert np.isinf(depth[~hit]).all() and (mine[~hit] == 0).all()


def test_mounts():
    head = MOUNTS["g1_head_d435i"]
    axis = head.optical_axis()
    assert math.degrees(math.atan2(-axis[2], axis[0])) == pytest.approx(47.6, abs=0.05)  # looks 47.6° down
    assert head.parent == "torso_link" and "d435_joint" in head.source
    trained = TrainedCamera.from_meta(META, 1).mount
    assert math.degrees(math.atan2(trained.optical_axis()[2], trained.optical_axis()[0])) == pytest.approx(20.0)
    np.testing.assert_allclose(MOUNTS["d435i_trained_pose"].rotation(), trained.rotation())
    assert MOUNTS["d435i_trained_pose"].pos == tuple(g1.CAMERA_MOUNT_POS)
    custom = CameraMount.parse("0.08,0,0.45,0,-20,0")
    np.testing.assert_allclose(custom.rotation(), trained.rotation(), atol=1e-12)
    assert CameraMount.parse("zed_mini_like") is MOUNTS["zed_mini_like"]
    with pytest.raises(ValueError, match=r"^camera mount 'nope': expected a preset \(g1_head_d435i, "):
        CameraMount.parse("nope")


def test_nearest_point_wins_and_what_falls_outside_is_no_return():
    cam = TrainedCamera.from_meta(META, 1)
    rep = Reprojector(TrainedCamera.from_meta(META, 1).mount, cam)  # the trained camera itself
    ray = np.array([0.05, -0.02, 1.0])
    behind, outside = np.array([0.0, 0.0, -1.0]), np.array([5.0, 0.0, 1.0])  # 79° off axis: beyond its 42° half-width
    out = rep(np.stack([2.0 * ray, 1.0 * ray, 3.0 * ray, behind, outside]))
    finite = np.isfinite(out)
    assert finite.sum() == 1 and out[finite][0] == pytest.approx(1.0)
    u, v = math.floor(8 + cam.focal * 0.05), math.floor(4.5 - cam.focal * 0.02)
    assert finite[v, u]
    assert np.isinf(rep(np.zeros((0, 3)))).all()
    with pytest.raises(ValueError, match=r"^reprojection: points shape \(4, 2\), expected \(N, 3\) metres$"):
        rep(np.zeros((4, 2)))


def test_a_wide_camera_on_the_papers_mount_reprojects_to_the_trained_frame(scene):
    """Geometry alone (numpy deprojection, no SDK): a ZED-Mini-like camera 31.5 mm left of the trained one."""
    mount, pin = MOUNTS["zed_mini_like"], NOMINAL_ZED_MINI_VGA
    for pos, radius in BALLS:
        scene.place(pos, radius)
        depth, rgb = scene.views(mount, pin, pin, (np.eye(3), np.zeros(3)))
        mask = (rgb[..., 0] > 200) & (rgb[..., 2] < 60) & (depth > 0)  # the orange ball
        points = (pin.rays() * depth[..., None])[mask]
        rep = Reprojector(mount, scene.trained.scaled(4))
        image = rep(points)
        assert_same_frame(node_frame((image, np.isfinite(image)))[0], scene.trained_frame())


def test_field_coverage_of_the_shipped_mounts():
    """What part of the trained view each mount's depth ∩ RGB sees (nominal datasheet intrinsics)."""
    trained = TrainedCamera.from_meta(META, 4)

    def cover(name, depth=NOMINAL_D435I_DEPTH, color=NOMINAL_D435I_COLOR, d2c=NOMINAL_D435I_DEPTH_TO_COLOR):
        views = [(depth, MOUNTS[name], (np.eye(3), np.zeros(3))), (color, MOUNTS[name], d2c)]
        return field_coverage(trained, views, depths=(1.0, 2.0, 3.0))

    assert all(c.fraction == 0.0 and c.azimuth_deg is None for c in cover("g1_head_d435i"))  # it looks at the floor
    moved = cover("d435i_trained_pose")[1]
    assert 0.5 < moved.fraction < 0.65  # the RGB camera's 69° × 42° of the trained 84.5° × 54°
    assert -35.5 < moved.azimuth_deg[0] < -33.5 and 33.5 < moved.azimuth_deg[1] < 35.5
    assert -22.0 < moved.elevation_deg[0] < -20.5 and 20.5 < moved.elevation_deg[1] < 22.0
    zed = cover("zed_mini_like", NOMINAL_ZED_MINI_VGA, NOMINAL_ZED_MINI_VGA, (np.eye(3), np.zeros(3)))
    assert min(c.fraction for c in zed) > 0.99


# ------------------------------------------------------------------------------ through pyrealsense2


def _fresh(head, timeout: float = 5.0):
    """``head()`` once a frame pair pushed by the test has come through the SDK's threads."""
    before, deadline = head.frames, time.monotonic() + timeout
    while head.frames == before:
        assert time.monotonic() < deadline, "no frame pair came through the software device"
        image = head()
        time.sleep(0.001)
    return image


@needs_rs
@pytest.mark.parametrize("size,align_to", [("424x240", "depth"), ("848x480", "depth"), ("424x240", "color")])
def test_a_software_d435i_gives_the_trained_cameras_frame(scene, size, align_to):
    """z16 depth (0.5 mm units) + rgb8 of the D435i on ``TEST_MOUNT`` through the SDK (syncer, align,
    point cloud), segmented and reprojected: the trained camera's 16 × 9 frame of the same scene,
    ball in the same cells, normalised depth within ``TOLERANCE``."""
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435

    depth_pin, color_pin = D435I_424 if size == "424x240" else (NOMINAL_D435I_DEPTH, NOMINAL_D435I_COLOR)
    device = SoftwareD435(depth_pin, color_pin, depth_units=0.0005)
    source = RealSenseCamera(RealSenseMode(depth_pin.width, depth_pin.height, 60, align_to=align_to),
                             device=device.device)
    balls = BALLS if size == "424x240" and align_to == "depth" else BALLS[:2]
    head = None
    for k, (pos, radius) in enumerate(balls):
        scene.place(pos, radius)
        depth, rgb = scene.views(TEST_MOUNT, depth_pin, color_pin)
        device.push(depth, rgb, time.time() * 1e3)
        if head is None:
            head = HeadCamera(source, META, TEST_MOUNT)
            image = head._last
            first = source.last
            assert first.depth_m.shape == (depth_pin.height, depth_pin.width)
            raw = np.where(depth > 0, np.round(depth / 0.0005) * 0.0005, 0)
            if align_to == "depth":  # the device's depth units, read from the device
                np.testing.assert_allclose(first.depth_m, raw, atol=1e-6)
        else:
            image = _fresh(head)
        frame, report = node_frame(image)
        assert report.reason == "ok", (k, report)
        assert_same_frame(frame, scene.trained_frame())
    source.close()


@needs_rs
def test_the_shipped_g1_mount_sees_no_ball_of_the_trained_view(scene):
    """The G1's head D435i looks 47.6° down: a ball the trained camera sees is out of its view, and a
    ball at its feet that it sees lies outside the trained view: both give an all-far frame."""
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435

    depth_pin, color_pin = D435I_424
    device = SoftwareD435(depth_pin, color_pin)
    source = RealSenseCamera(RealSenseMode(424, 240, 60), device=device.device)
    mount, head = MOUNTS["g1_head_d435i"], None
    for k, pos in enumerate([(2.0, 0.0, 1.5), (0.8, 0.0, 0.3)]):
        scene.place(pos, 0.1)
        depth, rgb = scene.views(mount, depth_pin, color_pin)
        device.push(depth, rgb, time.time() * 1e3)
        if head is None:
            head = HeadCamera(source, META, mount)
            image = head._last
        else:
            image = _fresh(head)
        seen = head.segmenter(source.last.rgb, source.last.depth_m).any()
        assert seen == (k == 1)  # the D435i sees the low ball only
        assert (scene.trained_frame() < 1).any() == (k == 0)  # the trained camera sees the high ball only
        assert not image[1].any() and (node_frame(image)[0] == 1.0).all()
    assert "sees 0 % of the trained camera's field of view at 2 m" in head.coverage_line()
    source.close()


@pytest.fixture(scope="module")
def recording(tmp_path_factory, scene):
    """A .db3 of six frame pairs (the ball coming closer) recorded while streaming them live, and what
    the live camera path gave for each: (path, [(frame number, depth m, rgb, node frame)])."""
    if RS_MISSING is not None:
        pytest.skip(RS_MISSING)
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435

    path = tmp_path_factory.mktemp("camera") / "throw.db3"
    depth_pin, color_pin = D435I_424
    device = SoftwareD435(depth_pin, color_pin)
    source = RealSenseCamera(RealSenseMode(424, 240, 60), device=device.device, record=path)
    live, head, t0 = [], None, time.time() * 1e3
    for k in range(6):
        scene.place((3.0 - 0.3 * k, 0.1 * k, 1.6 - 0.05 * k), 0.1)
        depth, rgb = scene.views(TEST_MOUNT, depth_pin, color_pin)
        device.push(depth, rgb, t0 + k * 1e3 / 60)  # captured at 60 Hz, however long the rendering takes
        if head is None:
            head = HeadCamera(source, META, TEST_MOUNT)
            image = head._last
        else:
            image = _fresh(head)
        f = source.last
        live.append((f.frame_number, f.depth_m.copy(), f.rgb.copy(), node_frame(image)[0]))
    source.close()
    return path, live


@needs_rs
def test_a_recording_replays_the_same_frames_then_goes_stale(recording):
    """The .db3 replayed through rs.pipeline, paced by a fake robot clock: the same depth (bit for bit),
    RGB and 16 × 9 frames as live, each when its recorded time has passed; after the last one the
    stream is stale: the node holds the frame, then blanks it."""
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera

    path, live = recording
    now = [100.0]
    source = RealSenseCamera(bag=path, clock=lambda: now[0])
    assert source.name.startswith("Intel RealSense D435I (serial 000000000001) recorded in throw.db3")
    head = HeadCamera(source, META, TEST_MOUNT)
    node = PerceptionNode(META)
    replayed, reasons, t0 = [], [], now[0]
    for step in range(40):  # 0.8 s of control steps at 50 Hz
        image = head() if step else head._last
        frame, report = node.process(*image, now=now[0])
        if head.frames > len(replayed):
            f = source.last
            replayed.append((f.frame_number, f.depth_m.copy(), f.rgb.copy(), frame, f.stamp))
        reasons.append(report.reason)
        now[0] += 0.02
    assert [r[0] for r in replayed] == [lv[0] for lv in live]
    for (_, depth, rgb, frame, _), (_, depth_l, rgb_l, frame_l) in zip(replayed, live):
        np.testing.assert_array_equal(depth, depth_l)
        np.testing.assert_array_equal(rgb, rgb_l)
        np.testing.assert_array_equal(frame, frame_l)
    stamps = [r[4] - t0 for r in replayed]
    np.testing.assert_allclose(stamps, np.arange(6) / 60, atol=1e-6)  # the recorded times, on the robot's clock
    assert (replayed[-1][3] < 1).any()  # the last frame shows the ball
    assert "stale_hold" in reasons and reasons[-1] == "stale_far"
    assert reasons.index("stale_hold") > reasons.index("ok")
    source.close()


@needs_rs
def test_no_camera_the_wrong_camera_and_a_mode_it_lacks_are_one_line():
    from pacman_rl.deploy.realsense import CameraError, RealSenseCamera, RealSenseMode, SoftwareD435, select_device

    with pytest.raises(CameraError, match=r"^no RealSense camera found: is it plugged in \(USB 3\)"):
        select_device([])
    d405 = SoftwareD435(*D435I_424, name="Intel RealSense D405", serial="42")
    with pytest.raises(CameraError, match=r"^found Intel RealSense D405 \(serial 42\), expected a D435 "):
        select_device([d405.device])
    with pytest.raises(CameraError, match=r"^found Intel RealSense D405 \(serial 42\), expected a D435 "):
        RealSenseCamera(device=d405.device)
    d435 = SoftwareD435(*D435I_424, extra_modes=((848, 480, 30), (848, 480, 15)))
    with pytest.raises(CameraError, match=r"^no RealSense camera with serial 7: found Intel RealSense D435I "):
        select_device([d435.device], serial="7")
    with pytest.raises(CameraError) as err:
        RealSenseCamera(RealSenseMode(848, 480, 90), device=d435.device)
    assert str(err.value) == ("Intel RealSense D435I (serial 000000000001): depth 848x480 z16 at 90 fps is not "
                              "offered (its depth z16 modes: 848x480@15/30, 424x240@60); pick one with --camera-mode")
    with pytest.raises(CameraError, match=r"color 640x480 rgb8 at 60 fps is not offered"):
        RealSenseCamera(RealSenseMode(424, 240, 60, 640, 480), device=d435.device)
    assert len(str(err.value).splitlines()) == 1


@needs_rs
def test_a_stale_or_silent_camera_is_held_then_blanked(scene):
    """Capture times come from the frames (global time: their age on the host's clock put on the robot's),
    so an old frame is stale as it arrives, and a camera that stops sending goes stale by the robot's clock."""
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435

    now, wall = [50.0], 1.7e9  # the robot's clock and the host's (fake: frames' ages are exact)
    device = SoftwareD435(*D435I_424)
    source = RealSenseCamera(RealSenseMode(424, 240, 60), device=device.device, clock=lambda: now[0],
                             wall_clock=lambda: wall)
    scene.place((2.0, 0.0, 1.5))
    depth, rgb = scene.views(TEST_MOUNT, *D435I_424)
    device.push(depth, rgb, wall * 1e3)
    head = HeadCamera(source, META, TEST_MOUNT)
    node = PerceptionNode(META)
    assert head._last[2] == now[0]  # captured now: age 0 on the host's clock, put on the robot's
    assert node.process(*head._last, now=now[0])[1].reason == "ok"
    reasons, ages = [], []
    for _ in range(40):  # the camera stops: 0.8 s of control steps with no new frame
        now[0] += 0.02
        image = head()
        reasons.append(node.process(*image, now=now[0])[1].reason)
        ages.append(now[0] - image[2])
    expect = ["repeat" if a <= 0.1 else "stale_hold" if a <= 0.6 else "stale_far" for a in ages]
    assert reasons == expect and reasons[-1] == "stale_far"  # held past 0.1 s, blank past 0.1 + 0.5 s
    device.push(depth, rgb, (wall - 0.3) * 1e3)  # a frame captured 0.3 s ago
    image = _fresh(head)
    assert now[0] - image[2] == pytest.approx(0.3, abs=1e-6)
    _, report = PerceptionNode(META).process(*image, now=now[0])
    assert report.stale and report.reason == "stale_hold"
    now[0] += 0.02
    device.push(depth, rgb, 5e5, domain="hardware_clock")  # the camera's own clock: tied to the robot's on arrival
    assert _fresh(head)[2] == pytest.approx(now[0], abs=1e-6)
    now[0] += 1 / 60
    device.push(depth, rgb, 5e5 + 1e3 / 60, domain="hardware_clock")
    assert _fresh(head)[2] == pytest.approx(now[0], abs=1e-6)
    source.close()


@needs_rs
def test_bad_input_is_one_line(tmp_path, recording):
    import pyrealsense2 as rs

    from pacman_rl.deploy.realsense import CameraError, HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435

    with pytest.raises(CameraError, match=r"^camera recording not found: .*nope\.db3$"):
        RealSenseCamera(bag=tmp_path / "nope.db3")
    junk = tmp_path / "junk.db3"
    junk.write_text("not a recording")
    with pytest.raises(CameraError, match=r"^cannot replay .*junk\.db3: Failed to open \.db3 file"):
        RealSenseCamera(bag=junk)
    # a recording of depth alone
    sd = rs.software_device()
    sd.register_info(rs.camera_info.name, "Intel RealSense D435I")
    sensor = sd.add_sensor("Stereo Module")
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = \
        rs.stream.depth, 0, 0, 8, 6, 30, 2, rs.format.z16
    profile = sensor.add_video_stream(vs).as_video_stream_profile()
    depth_only = tmp_path / "depth_only.db3"
    recorder = rs.recorder(str(depth_only), sd)
    sensor_r = recorder.query_sensors()[0]
    sensor_r.open(sensor_r.get_stream_profiles()[0])
    sensor_r.start(lambda f: None)
    frame = rs.software_video_frame()
    frame.pixels, frame.stride, frame.bpp, frame.timestamp, frame.frame_number, frame.profile = \
        np.zeros((6, 8), np.uint16), 16, 2, time.time() * 1e3, 0, profile
    frame.domain = rs.timestamp_domain.global_time
    sensor.on_video_frame(frame)
    time.sleep(0.05)
    sensor_r.stop()
    sensor_r.close()
    del recorder, sensor_r
    with pytest.raises(CameraError, match=r"depth_only\.db3 holds no RGB stream: record depth and RGB"):
        RealSenseCamera(bag=depth_only)
    with pytest.raises(CameraError, match=r"^cannot record to .*: folder .*missing does not exist$"):
        RealSenseCamera(device=SoftwareD435(*D435I_424).device, mode=RealSenseMode(424, 240, 60),
                        record=tmp_path / "missing" / "x.db3")
    device = SoftwareD435(*D435I_424)
    with pytest.raises(ValueError, match=r"^SoftwareD435.push: depth shape \(240, 100\), the depth stream is "):
        device.push(np.zeros((240, 100)), np.zeros((240, 424, 3), np.uint8), 0.0)
    with pytest.raises(ValueError, match=r"^camera mode '848x480': expected WxH@FPS"):
        RealSenseMode.parse("848x480")
    source = RealSenseCamera(bag=recording[0])
    with pytest.raises(CameraError, match=r"^segmenter function: mask shape \(3, 3\), expected \(240, 424\)"):
        HeadCamera(source, META, TEST_MOUNT, segmenter=lambda rgb, depth: np.zeros((3, 3), bool))
    source.close()
    with pytest.raises(CameraError, match="read after close"):
        source.read()


def _camera_export(tmp_path):
    cfg = load_config("base.yaml", ["env.perception=fixed_camera", "env.camera.supersample=4"])
    layout = actor_layout(4, "fixed_camera")
    dim = max(s.stop for s in layout.values())
    torch.jit.script(LinearPolicy(dim, 0.01)).save(str(tmp_path / "policy.pt"))
    (tmp_path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    return tmp_path


@needs_rs
def test_pacman_play_replays_a_recording_on_the_dry_run_g1(tmp_path, recording, capsys):
    from pacman_rl.cli import play_main

    policy = str(_camera_export(tmp_path))
    play_main(["--policy", policy, "--backend", "unitree", "--dry-run", "--camera", "realsense", "--camera-bag",
               str(recording[0]), "--camera-mount", "0.06,0.0175,0.43,1.7189,-15,4", "--seconds", "1",
               "--throws", "0", "--no-realtime"])
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("camera: Intel RealSense D435I (serial 000000000001) recorded in throw.db3 on mount "
                             "custom sees 61 % of the trained camera's field of view at 2 m")
    assert out[-1].startswith("50 steps")
    for argv, message in (
            (["--camera-bag", str(tmp_path / "none.db3")], "error: camera recording not found: "),
            (["--camera-mount", "bad"], "error: camera mount 'bad': expected a preset"),
            (["--backend", "mujoco"], "error: --camera realsense is the G1's head camera: use it with --backend "
                                      "unitree")):
        with pytest.raises(SystemExit) as exit_:
            base = ["--policy", policy, "--backend", "unitree", "--dry-run", "--camera", "realsense", "--camera-bag",
                    str(recording[0])]
            play_main(base + argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code == 2 and len(err) == 1 and err[0].startswith(message), err


class _StampedCamera(MujocoBackend):
    """The MuJoCo robot with a camera that says when its frames were captured: ``lag`` s ago."""

    def __init__(self, lag: float):
        super().__init__(image_size=(64, 36))
        self.lag = lag

    def camera(self):
        depth, mask = super().camera()
        return depth, mask, float(self.data.time) - self.lag


@pytest.mark.parametrize("perception", ["fixed_camera", "state"])
def test_the_loop_gates_a_cameras_own_stamps(tmp_path, perception):
    """A camera giving (depth, mask, capture time): the loop's perception node judges the frame's age
    against the robot's clock (fresh: gated as usual; 0.3 s old: held as stale), and the estimator of a
    state policy (--ball-source estimator) takes the same three-part reading."""
    from pacman_rl.deploy.loop import DeployLoop

    cfg = load_config("base.yaml", [f"env.perception={perception}", "env.camera.supersample=4"])
    layout = actor_layout(4, perception)
    dim = max(s.stop for s in layout.values())
    torch.jit.script(LinearPolicy(dim, 0.01)).save(str(tmp_path / "policy.pt"))
    (tmp_path / "policy.json").write_text(json.dumps(policy_metadata(cfg, layout, dim, 0)))
    for lag, stale in ((0.0, False), (0.3, True)):
        source = "estimator" if perception == "state" else "truth"
        loop = DeployLoop(tmp_path, _StampedCamera(lag), realtime=False, ball_source=source)
        for _ in range(3):
            loop.step()
        if perception == "fixed_camera":
            assert loop.last_report.stale is stale and loop.last_report.age == pytest.approx(lag)
        else:
            assert loop.estimator.estimate is not None


@needs_rs
def test_the_camera_thread_never_blocks_a_step_and_gives_the_newest_frame(scene):
    """``HeadCamera(threaded=True)``: ``camera()`` returns at once whether or not a frame pair has
    come (the last result, with its capture stamp, so the node can call it stale); a pair pushed
    to the device comes through on the camera's thread, with its stamp and a measured latency; an
    error on the thread is raised by the next ``camera()``; ``close`` stops the thread."""
    from pacman_rl.deploy.realsense import CameraError, HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435

    depth_pin, color_pin = D435I_424
    device = SoftwareD435(depth_pin, color_pin)
    source = RealSenseCamera(RealSenseMode(424, 240, 60), device=device.device)
    scene.place((2.5, 0.1, 1.5), 0.1)
    depth, rgb = scene.views(TEST_MOUNT, depth_pin, color_pin)
    device.push(depth, rgb, time.time() * 1e3)
    head = HeadCamera(source, META, TEST_MOUNT, threaded=True)
    assert head.thread is not None and head.thread.is_alive()
    first = head()
    t0 = time.perf_counter()
    for _ in range(200):  # no new frames: every call returns the last result at once
        again = head()
    assert (time.perf_counter() - t0) / 200 < 1e-3 and again[2] == first[2]
    scene.place((2.0, -0.1, 1.4), 0.1)
    depth, rgb = scene.views(TEST_MOUNT, depth_pin, color_pin)
    device.push(depth, rgb, time.time() * 1e3)
    deadline = time.monotonic() + 5.0
    while head()[2] == first[2]:
        assert time.monotonic() < deadline, "the thread gave no new frame pair"
        time.sleep(0.001)
    newest = head()
    summary = head.summary()
    assert newest[2] > first[2] and newest[1].any() and summary["frame_pairs"] >= 1
    assert summary["latency_mean_ms"] >= 0 and summary["segment_ms"] > 0
    frame, report = node_frame(newest)
    assert report.reason == "ok"
    head._error = CameraError("the camera went away")  # what the thread leaves when a read fails
    with pytest.raises(CameraError, match="went away"):
        head()
    head.close()
    assert not head.thread.is_alive()


class BreakingSegmenter:
    """The colour segmenter until its ``after``-th image, then a ``ValueError`` (picklable: it goes to a
    camera process)."""

    def __init__(self, after: int):
        from pacman_rl.deploy.segmenter import ColorSegmenter

        self.inner, self.after, self.calls = ColorSegmenter(("orange",)), after, 0

    def __call__(self, rgb, depth):
        self.calls += 1
        if self.calls > self.after:
            raise ValueError("the segmenter broke")
        return self.inner(rgb, depth)


@needs_rs
def test_the_camera_process_gives_the_newest_frame_at_once_on_the_robots_clock(scene, tmp_path):
    """``CameraProcess``: a software D435i streaming two scenes (the ball at two places) at 60 Hz in
    the child. ``camera()`` never waits (its median call well under a millisecond); each result is,
    bit for bit, what ``HeadCamera`` makes of that frame pair in this process; both pairs come
    through, newest first (the stamps of successive new results rise, each within two frame periods
    of the parent's clock); the stamps are on the parent's clock (here 1000 s ahead of
    ``time.monotonic``: mirrored, not the child's own); while the child holds the slot's lock (a
    write) a call returns the result it had, without waiting; a failure in the child is one
    ``CameraError`` at the next call; ``close`` ends the child."""
    from functools import partial

    from pacman_rl.deploy.camera_process import CameraProcess
    from pacman_rl.deploy.realsense import CameraError, HeadCamera, SoftwarePlayback

    depth_pin, color_pin = D435I_424
    views = []
    for pos in ((2.5, 0.1, 1.5), (2.0, -0.3, 1.3)):
        scene.place(pos, 0.1)
        views.append(scene.views(TEST_MOUNT, depth_pin, color_pin))
    path = tmp_path / "two.npz"
    np.savez(path, depth=np.stack([v[0] for v in views]), rgb=np.stack([v[1] for v in views]))
    opener = partial(SoftwarePlayback, str(path), depth_pin, color_pin, 60)
    inline = []  # what HeadCamera makes of each scene here: the reference
    for k in range(2):
        one = {"depth": np.stack([views[k][0]]), "rgb": np.stack([views[k][1]])}
        head = HeadCamera(SoftwarePlayback(one, depth_pin, color_pin, 60), META, TEST_MOUNT)
        inline.append(head()[0])
        head.close()
    assert not np.array_equal(inline[0], inline[1], equal_nan=True)
    clock = lambda: 1000.0 + time.monotonic()  # noqa: E731 - a robot clock the child cannot read itself
    camera = CameraProcess(opener, META, TEST_MOUNT, clock=clock)
    try:
        seen, stamps, calls, ages = set(), [], [], []
        deadline = time.monotonic() + 10.0
        while len(stamps) < 12:
            assert time.monotonic() < deadline, f"{len(stamps)} new results in 10 s"
            t0 = time.perf_counter()
            depth, mask, stamp = camera()
            calls.append(time.perf_counter() - t0)
            if not stamps or stamp != stamps[-1]:
                assert stamps == [] or stamp > stamps[-1]
                ages.append(clock() - stamp)  # on our clock
                match = [k for k in range(2) if np.array_equal(depth, inline[k], equal_nan=True)]
                assert len(match) == 1 and np.array_equal(mask, np.isfinite(depth))
                seen.add(match[0])
                stamps.append(stamp)
            time.sleep(0.004)
        assert seen == {0, 1}
        # the newest: a result is at most a few frame periods old (one scheduling hiccup of a loaded
        # 2-core machine allowed: a queue of old results would age without bound)
        assert min(ages) >= 0.0 and np.median(ages) < 2.5 / 60 + 0.05 and max(ages) < 0.5, ages
        assert np.median(calls) < 2e-4, np.median(calls)
        held: list = []
        with camera._lock:  # the child mid-write: the step gets the result it had, at once
            camera._seq = -1.0  # as if a newer result were waiting behind the lock
            caller = threading.Thread(target=lambda: held.extend(camera() for _ in range(20)), daemon=True)
            caller.start()
            caller.join(timeout=2.0)
            assert not caller.is_alive(), "camera() waited for the child's lock"
        assert all(h[2] == stamps[-1] or h[2] == held[0][2] for h in held)
        assert len({h[2] for h in held}) == 1  # nothing new comes through a held slot
        summary = camera.summary()
        assert summary["frame_pairs"] >= 11 and summary["segment_ms"] > 0 and camera.frames >= 12
        assert camera.coverage_line().startswith("camera: Intel RealSense D435I")
    finally:
        camera.close()
    assert not camera.process.is_alive()
    broken = CameraProcess(opener, META, TEST_MOUNT, BreakingSegmenter(after=3))
    try:
        with pytest.raises(CameraError, match="head camera process: ValueError: the segmenter broke"):
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                broken()
                time.sleep(0.005)
    finally:
        broken.close()


@needs_rs
@pytest.mark.long
def test_on_the_realsense_path_the_switch_hands_over_at_each_throw_and_back():
    """A fixed-camera policy with the walk policy, the head camera a software D435i fed each step
    with the simulated robot's own view of the scene (mount ``d435i_trained_pose``): the switch,
    deciding from the robot's own eyes (the estimator on the reprojected frame), hands over within
    each throw's flight and takes the robot back after it. The camera (mode 424 × 240 @ 30) gets a frame
    pair after every other control step, 25 Hz; two throws in 3 s. Long (about 11 s on an idle
    core, 15 s beside another test): each pair ray-casts the D435i's two 424 × 240 images of the
    scene and runs the whole camera path through the SDK."""
    import mujoco

    from pacman_rl.contract import load_policy
    from pacman_rl.deploy.loop import DeployLoop
    from pacman_rl.deploy.mujoco_backend import MujocoBackend, mount_views
    from pacman_rl.deploy.realsense import HeadCamera, RealSenseCamera, RealSenseMode, SoftwareD435
    from pacman_rl.deploy.reprojection import MOUNTS
    from pacman_rl.deploy.unitree import G1LowLevel
    from pacman_rl.envs.launcher import seeded_throws
    from pacman_rl.robot import g1
    from pacman_rl.sim.scene import BALL_GROUP, ROBOT_COLLISION_GROUP

    policy, walk = "policies/link_cbf_fixedcam/export", "policies/walk/export"
    meta = load_policy(policy)[1]
    sim = MujocoBackend()
    mount = MOUNTS["d435i_trained_pose"]
    depth_pin, color_pin = D435I_424
    device = SoftwareD435(depth_pin, color_pin, fps=30)
    torso = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
    groups = np.zeros(6, dtype=np.uint8)
    groups[[0, BALL_GROUP, ROBOT_COLLISION_GROUP]] = 1

    def feed():  # what the camera sees now, stamped now
        depth, rgb = mount_views(sim.model, sim.data, torso, mount, device.depth_intrinsics, device.color_intrinsics,
                                 device.depth_to_color, groups)
        device.push(depth, rgb, time.time() * 1e3)

    class Fed(G1LowLevel):
        steps = 0

        def send_targets(self, q_target):
            super().send_targets(q_target)
            self.steps += 1
            if self.steps % 2 == 0:  # 25 Hz beside the loop's 50 Hz
                feed()

    source = RealSenseCamera(RealSenseMode(424, 240, 30), device=device.device, clock=lambda: float(sim.data.time))
    for _ in range(2):  # streaming: the first frames come through the SDK's threads
        feed()
    time.sleep(0.05)
    head = HeadCamera(source, meta["depth"], mount)
    backend = Fed(meta, dry_run=True, sim=sim, camera=head)
    loop = DeployLoop(policy, backend, walk, realtime=False)
    throws, times = seeded_throws(2, 1), [0.5, 1.8]  # each throw's dodge is over in about 0.9 s
    pending, fired, modes = list(enumerate(times)), [], []
    for step in range(150):
        while pending and sim.read_state().stamp >= pending[0][1] - 1e-9:
            k, _ = pending.pop(0)
            sim.throw(throws, k)
            fired.append(step)
        loop.step()
        modes.append(loop.mode)
    loop.shutdown()
    for k, at in enumerate(fired):
        window = modes[at : at + 31]
        assert modes[at - 1] == "walk" and "dodge" in window, (k, modes[at - 5 : at + 31])
        end = fired[k + 1] if k + 1 < len(fired) else len(modes)
        assert "walk" in modes[at + window.index("dodge") : end], k  # taken back before the next throw
