"""The G1's head camera through librealsense: a D435/D435i, or a recording of one, as the deploy loop's
camera — depth and RGB aligned, segmented, and reprojected into the camera the policy was trained with.

Owns the SDK side of the camera path:

- ``RealSenseCamera``: opens the connected camera (``select_device``: by product and serial) or any
  ``rs.device`` handed to it (an ``rs.software_device`` in tests), checks the requested mode against
  the modes the device offers, streams depth (z16) and RGB (rgb8) through an ``rs.syncer``, aligns
  them (``rs.align``, colour to depth by default), and gives each frame pair with the device's
  depth units and intrinsics, the SDK's point cloud (``rs.pointcloud``) and a capture time on the
  robot's clock; it records what it streams (``rs.recorder``) and replays a recording through its
  playback device (``context.load_device``: the recorded sensors into an ``rs.syncer``, as a live
  camera's), paced by the robot's clock;
- ``SoftwareD435``: an ``rs.software_device`` that offers a D435i's streams and takes frames from code
  (tests, the latency bench, a desk without a camera);
- ``HeadCamera``: the callable ``G1LowLevel(camera=...)`` takes: camera → ball segmenter on the
  aligned RGB → the ball's 3-D points reprojected into the trained camera
  (``deploy/reprojection.py``) → (depth (9k·m, 16k·m) m, mask, stamp) for the perception node, whose
  gates (staleness included) stay as they are.

Every expected failure is one line (``CameraError``): pyrealsense2 or libusb missing, no camera,
the wrong camera, a mode the camera does not offer, a missing or unreadable recording, a
recording without depth or RGB, no frames in time, a segmenter's mask of the wrong shape.
pyrealsense2 is imported only when a camera is opened. This module imports neither warp nor
mujoco_warp (nor mujoco).

Clock: a frame's SDK timestamp is in ms on the host's wall clock (``global_time`` /
``system_time`` domains: a D400's default) or the camera's own (``hardware_clock``). The first two
become ``clock() − (wall_clock() − timestamp)``: its age, put on the robot's clock. A hardware
clock is tied to the robot's by the smallest (arrival − timestamp) seen so far (it restarts when
the hardware counter wraps). A recording is replayed so that its first frame is "now" and each
later frame comes when the robot's clock has advanced by its recorded offset; after the last
frame the stream goes stale, and the perception node holds, then blanks, the frame.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pacman_rl.deploy.reprojection import (
    MOUNTS,
    NOMINAL_D435I_COLOR,
    NOMINAL_D435I_DEPTH,
    NOMINAL_D435I_DEPTH_TO_COLOR,
    CameraMount,
    Coverage,
    Pinhole,
    Reprojector,
    TrainedCamera,
    field_coverage,
    oversample_for,
)
from pacman_rl.deploy.segmenter import BallSegmenter, ColorSegmenter

if TYPE_CHECKING:
    from pacman_rl.deploy.perception_node import GateConfig

PRODUCTS = ("D435",)
"""Accepted cameras: the product name must contain one of these (D435, D435i, D435f, D435if)."""
INSTALL = "pip install -c constraints.txt -e '.[g1]' and the system's libusb-1.0 (apt-get install libusb-1.0-0)"


class CameraError(RuntimeError):
    """The camera path cannot run (one line: what, which device or file, how to fix)."""


def import_realsense():
    """``pyrealsense2``, or one ``CameraError`` line saying how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CameraError(f"the RealSense camera needs pyrealsense2 ({first}): {INSTALL}") from None
    return rs


@dataclass(frozen=True)
class RealSenseMode:
    """The streams asked of the camera: depth z16 and RGB rgb8 at one rate, aligned in one frame."""

    width: int = 848
    """Depth image width, px (a D435i: 848 × 480 up to 90 fps; 640 × 480, 424 × 240 …)."""
    height: int = 480
    """Depth image height, px."""
    fps: int = 60
    """Frame rate of both streams, Hz (above the 50 Hz control rate; RGB reaches 60 only up to 848 × 480)."""
    color_width: int | None = None
    """RGB width, px (None: the depth width; 848 × 480 keeps the sensor's 69° field, 640 × 480 crops to ≈ 55°)."""
    color_height: int | None = None
    """RGB height, px (None: the depth height)."""
    align_to: str = "depth"
    """``depth``: RGB aligned to depth (keeps depth's field and resolution; no colour at its edges);
    ``color``: depth aligned to RGB (the image is the RGB camera's)."""

    def __post_init__(self):
        if self.align_to not in ("depth", "color"):
            raise ValueError(f"RealSenseMode.align_to: {self.align_to!r}, expected 'depth' or 'color'")
        if min(self.width, self.height, self.fps, *self.color_size) < 1:
            raise ValueError(f"RealSenseMode: sizes and fps must be ≥ 1, got {self}")

    @property
    def color_size(self) -> tuple[int, int]:
        return (self.color_width or self.width, self.color_height or self.height)

    @classmethod
    def parse(cls, text: str, align_to: str = "depth") -> RealSenseMode:
        """``WxH@FPS`` (both streams) or ``WxH@FPS,CWxCH`` (RGB at another size); one line otherwise."""
        try:
            main, _, color = text.partition(",")
            size, _, fps = main.partition("@")
            w, h = (int(v) for v in size.lower().split("x"))
            cw, ch = (int(v) for v in color.lower().split("x")) if color else (None, None)
            return cls(w, h, int(fps), cw, ch, align_to)
        except ValueError:
            raise ValueError(f"camera mode {text!r}: expected WxH@FPS or WxH@FPS,CWxCH (e.g. 848x480@60)") from None


# ---------------------------------------------------------------------------------------- devices

def _info(device, what) -> str:
    rs = import_realsense()
    key = getattr(rs.camera_info, what)
    return device.get_info(key) if device.supports(key) else "?"


def describe(device) -> str:
    """``Intel RealSense D435I (serial 123…)``."""
    return f"{_info(device, 'name')} (serial {_info(device, 'serial_number')})"


def select_device(devices, serial: str | None = None, products: tuple[str, ...] = PRODUCTS):
    """The camera to open from ``devices`` (a ``context.query_devices()`` list): the one with ``serial``,
    else the only / first one; one ``CameraError`` line when there is none or it is not a D435/D435i."""
    devices = list(devices)
    if not devices:
        raise CameraError("no RealSense camera found: is it plugged in (USB 3), powered, and not held by another "
                          "process? (`rs-enumerate-devices` lists what librealsense sees; replay a recording with "
                          "--camera-bag FILE)")
    if serial is not None:
        chosen = [d for d in devices if _info(d, "serial_number") == serial]
        if not chosen:
            raise CameraError(f"no RealSense camera with serial {serial}: found {', '.join(map(describe, devices))}")
        device = chosen[0]
    else:
        device = devices[0]
    name = _info(device, "name")
    if not any(p.lower() in name.lower() for p in products):
        raise CameraError(f"found {describe(device)}, expected a {'/'.join(products)} (the G1's head camera): "
                          "this camera path is calibrated for its streams")
    return device


def _profiles(sensor):
    out = []
    for p in sensor.get_stream_profiles():
        if p.is_video_stream_profile():
            v = p.as_video_stream_profile()
            out.append((v, p.stream_type(), p.format(), v.width(), v.height(), p.fps()))
    return out


def find_profile(device, stream: str, fmt: str, width: int, height: int, fps: int):
    """(sensor, profile) of ``device`` streaming ``stream`` in ``fmt`` at width × height @ fps, or one
    ``CameraError`` line listing what it offers instead."""
    rs = import_realsense()
    want_stream, want_fmt = getattr(rs.stream, stream), getattr(rs.format, fmt)
    offered = []
    for sensor in device.query_sensors():
        for prof, st, f, w, h, r in _profiles(sensor):
            if st == want_stream and f == want_fmt:
                if (w, h, r) == (width, height, fps):
                    return sensor, prof
                offered.append((w, h, r))
    if not offered:
        raise CameraError(f"{describe(device)} offers no {stream} stream in {fmt}")
    sizes = {}
    for w, h, r in sorted(set(offered)):
        sizes.setdefault((w, h), []).append(str(r))
    listing = ", ".join(f"{w}x{h}@{'/'.join(rates)}" for (w, h), rates in sorted(sizes.items(), reverse=True))
    raise CameraError(f"{describe(device)}: {stream} {width}x{height} {fmt} at {fps} fps is not offered "
                      f"(its {stream} {fmt} modes: {listing}); pick one with --camera-mode")


# ---------------------------------------------------------------------------------------- frames

def _rotation(extrinsics) -> tuple[np.ndarray, np.ndarray]:
    """librealsense extrinsics (column-major rotation, translation in m) → (R (3, 3), t (3,)), to ← from."""
    return (np.asarray(extrinsics.rotation, dtype=np.float64).reshape(3, 3).T,
            np.asarray(extrinsics.translation, dtype=np.float64))


def _pinhole(profile) -> Pinhole:
    k = profile.as_video_stream_profile().get_intrinsics()
    return Pinhole(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy)


@dataclass
class RealSenseFrame:
    """One aligned depth + RGB pair as the camera gave it."""

    depth_m: np.ndarray
    """(H, W) float32 planar depth, m (the device's z16 × its depth units); 0 = no return."""
    rgb: np.ndarray
    """(H, W, 3) uint8 RGB aligned pixel for pixel with ``depth_m`` (0 where the RGB camera does not see)."""
    stamp: float
    """Capture time on the robot's clock, s."""
    frame_number: int
    """The depth frame's number (the device's count; a recording keeps it)."""
    timestamp_ms: float
    """The SDK's timestamp of the frame pair, ms, in ``domain``."""
    domain: str
    """``global_time`` | ``system_time`` | ``hardware_clock`` (the SDK's timestamp domain)."""
    intrinsics: Pinhole
    """Of the aligned image (the depth camera's with ``align_to="depth"``)."""
    image_to_depth: tuple[np.ndarray, np.ndarray]
    """(R, t): the depth camera's optical frame ← the aligned image's (identity when aligned to depth)."""
    depth_intrinsics: Pinhole
    """Of the depth stream (the device's calibration)."""
    color_intrinsics: Pinhole
    """Of the RGB stream."""
    depth_to_color: tuple[np.ndarray, np.ndarray]
    """(R, t): RGB optical frame ← depth optical frame, the device's calibration."""
    _depth_frame: object = field(default=None, repr=False)
    _pointcloud: object = field(default=None, repr=False)
    _keep: tuple = field(default=(), repr=False)

    def points(self) -> np.ndarray:
        """(H, W, 3) float32: each pixel's 3-D point in the aligned image's optical frame, m, from the SDK's
        deprojection (``rs.pointcloud``, the device's intrinsics and distortion model); 0 where no return."""
        pts = self._pointcloud.calculate(self._depth_frame)
        self._keep = (*self._keep, pts)
        h, w = self.depth_m.shape
        return np.asanyarray(pts.get_vertices()).view(np.float32).reshape(h, w, 3)


class RealSenseCamera:
    """Aligned depth + RGB from a D435/D435i (or any ``rs.device`` given), or from a recording.

    ``bag``: replay this file (what ``record`` wrote: pyrealsense2 2.59 writes
    ROS 2 ``.db3`` and reads it and the ROS 1 ``.bag`` of older versions); else ``device`` (an
    ``rs.device`` such as ``SoftwareD435().device``), else the connected camera with ``serial`` (any
    serial if None). ``record``: write every frame streamed from the device to this file.
    ``clock``: the robot's clock, s (``time.monotonic`` on the G1, the simulation's time in a dry
    run); ``wall_clock``: the host's ``time.time`` (the base of global-time stamps). ``timeout``: how
    long ``wait`` waits for the first frame pair, s.
    """

    def __init__(self, mode: RealSenseMode | None = None, device=None, bag: str | Path | None = None,
                 record: str | Path | None = None, serial: str | None = None, products: tuple[str, ...] = PRODUCTS,
                 clock=time.monotonic, wall_clock=time.time, timeout: float = 5.0, context=None):
        if bag is not None and (device is not None or record is not None):
            raise ValueError("RealSenseCamera: a recording (bag) is replayed on its own: no device, no record")
        self.rs = rs = import_realsense()
        self.mode = mode or RealSenseMode()
        self.clock, self.wall_clock, self.timeout = clock, wall_clock, float(timeout)
        self.bag = Path(bag) if bag is not None else None
        self._align = rs.align(rs.stream.depth if self.mode.align_to == "depth" else rs.stream.color)
        self._pointcloud = rs.pointcloud()
        self._last_number = -1
        self._lone: list[list] = [[], []]
        self._partner = None
        self._composer = rs.processing_block(self._compose)
        self._composed = rs.frame_queue(1, keep_frames=True)
        self._composer.start(self._composed)
        self._pair_ms = 500.0 / self.mode.fps
        self._last: RealSenseFrame | None = None
        self._hw_offset: float | None = None
        self._hw_last = -math.inf
        self._sensors: list = []
        self._recorder = None
        self.record: Path | None = None
        """The file being recorded to (None: not recording)."""
        self.closed = False
        if self.bag is not None:
            self._open_bag(self.bag)
        else:
            if device is None:
                ctx = context or rs.context()
                device = select_device(ctx.query_devices(), serial, products)
            else:
                select_device([device], serial, products)
            self.name = describe(device)
            self._open_device(device, record)

    # ------------------------------------------------------------------ opening

    def _open_device(self, device, record) -> None:
        rs, m = self.rs, self.mode
        # check the mode on the device itself (clear message), then open it on the recorder's sensors
        find_profile(device, "depth", "z16", m.width, m.height, m.fps)
        find_profile(device, "color", "rgb8", *m.color_size, m.fps)
        if record is not None:
            record = Path(record)
            if not record.parent.is_dir():
                raise CameraError(f"cannot record to {record}: folder {record.parent} does not exist")
            try:
                device = self._recorder = rs.recorder(str(record), device)
            except RuntimeError as err:
                raise CameraError(f"cannot record to {record}: {_first_line(err)}") from None
        self.record = record
        depth_sensor, depth = find_profile(device, "depth", "z16", m.width, m.height, m.fps)
        color_sensor, color = find_profile(device, "color", "rgb8", *m.color_size, m.fps)
        self._depth_to_color = _rotation(depth.get_extrinsics_to(color))
        self._syncer = rs.syncer(4)
        by_sensor: dict[str, tuple] = {}  # a camera with depth and RGB on one sensor opens both at once
        for sensor, prof in ((depth_sensor, depth), (color_sensor, color)):
            by_sensor.setdefault(sensor.get_info(rs.camera_info.name), (sensor, []))[1].append(prof)
        try:
            for sensor, profs in by_sensor.values():
                sensor.open(profs if len(profs) > 1 else profs[0])
                self._sensors.append(sensor)
            for sensor in self._sensors:
                sensor.start(self._syncer)
        except RuntimeError as err:
            self.close()
            raise CameraError(f"cannot start {self.name}: {_first_line(err)} (is another process using it?)") from None

    def _open_bag(self, bag: Path) -> None:
        rs = self.rs
        if not bag.is_file():
            raise CameraError(f"camera recording not found: {bag}")
        self._context = rs.context()  # the playback device's own (kept while it plays)
        try:
            device = self._context.load_device(str(bag))
        except RuntimeError as err:
            reason = _first_line(err).split("Reason: ")[-1]
            raise CameraError(f"cannot replay {bag}: {reason}") from None
        streams: dict = {}  # stream → (sensor's index, sensor, profile): the first recorded of each
        for k, sensor in enumerate(device.query_sensors()):
            for p in sensor.get_stream_profiles():
                if p.is_video_stream_profile() and p.stream_type() in (rs.stream.depth, rs.stream.color):
                    streams.setdefault(p.stream_type(), (k, sensor, p))
        missing = [name for name, st in (("depth", rs.stream.depth), ("RGB", rs.stream.color)) if st not in streams]
        if missing:
            raise CameraError(f"{bag} holds no {' and no '.join(missing)} stream: record depth and RGB "
                              "(pacman-play --camera realsense --camera-record FILE)")
        depth, color = streams[rs.stream.depth][2], streams[rs.stream.color][2]
        if color.format() not in (rs.format.rgb8, rs.format.bgr8):
            raise CameraError(f"{bag}: RGB stream in {color.format()}, expected rgb8 or bgr8")
        self._bgr = color.format() == rs.format.bgr8
        self._pair_ms = 500.0 / max(1, depth.fps())
        self._depth_to_color = _rotation(depth.get_extrinsics_to(color))
        self.name = f"{describe(device)} recorded in {bag.name}"
        self._playback = playback = device.as_playback()
        # Room for what is read in real time below (the first frames); then the playback waits for the reader.
        self._syncer = rs.syncer(16)
        by_sensor: dict[int, tuple] = {}
        for k, sensor, prof in (streams[rs.stream.depth], streams[rs.stream.color]):
            by_sensor.setdefault(k, (sensor, []))[1].append(prof)
        try:
            for sensor, profs in by_sensor.values():
                sensor.open(profs if len(profs) > 1 else profs[0])
                self._sensors.append(sensor)
            # The playback reads the file from the moment its first sensor starts, and a recorded sensor
            # not started yet drops what is read for it: started one after the other (as rs.pipeline
            # does), the later one lost its first frames, and the replay its first pairs, whenever this
            # thread was slower to start it than the playback's to read them (on a loaded CPU, the first
            # 1 to 3 pairs of 6 in 1 start of 8; starved, in over half). Paused, it reads nothing until
            # both run. It is paused and resumed in real time: pause() and resume() wait for the
            # playback's thread, which in real time never waits for the reader (in non-real time it
            # does, and a resume then took 10 s); right after, real time is off, so that every frame
            # waits for a slow reader.
            playback.set_real_time(True)
            playback.pause()
            for sensor in self._sensors:
                sensor.start(self._syncer)
            playback.resume()
            playback.set_real_time(False)
        except RuntimeError as err:
            self.close()
            raise CameraError(f"cannot replay {bag}: {_first_line(err)}") from None
        self._duration_ns = playback.get_duration().total_seconds() * 1e9
        self._pending = None
        self._ended = False
        self._replay_t0: float | None = None
        self._replay_ts0 = 0.0

    # ------------------------------------------------------------------ reading

    def _pair(self, frames):
        """A new (depth, RGB) frameset from ``frames`` (any frameset the syncer gave, live or replayed), or
        None. The syncer pairs depth with RGB, except while it is still learning the streams (the first
        frames) and when a frame misses its match window: those come alone. Only frames whose
        timestamps are within half a frame period form a pair; the others wait
        here (the last few of each stream) for their partner, joined with the SDK's
        ``allocate_composite_frame``. A pair older than the last one given is dropped."""
        if not frames:
            return None
        frames = frames.as_frameset()
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not (depth and color and abs(depth.get_timestamp() - color.get_timestamp()) <= self._pair_ms):
            for i, f in enumerate((depth, color)):
                if f and all(g.get_frame_number() != f.get_frame_number() for g in self._lone[i]):
                    self._lone[i] = [*self._lone[i], f][-4:]
            frames = self._match()
            if frames is None:
                return None
            depth, color = frames.get_depth_frame(), frames.get_color_frame()
        # what waits for a partner and is not newer than this pair never pairs any more
        for i, f in enumerate((depth, color)):
            self._lone[i] = [g for g in self._lone[i] if g.get_timestamp() > f.get_timestamp()]
        if depth.get_frame_number() <= self._last_number:
            return None
        return frames

    def _match(self):
        """The oldest waiting depth frame with a waiting RGB frame of its time, as one frameset, or None."""
        for depth in self._lone[0]:
            for color in self._lone[1]:
                if abs(depth.get_timestamp() - color.get_timestamp()) <= self._pair_ms:
                    self._partner = color
                    self._composer.invoke(depth)
                    self._partner = None
                    return self._composed.wait_for_frame(1000).as_frameset()
        return None

    def _compose(self, depth, source) -> None:
        source.frame_ready(source.allocate_composite_frame([depth, self._partner]))

    def _next_live(self, wait: bool):
        """The newest new pair waiting in the syncer (older ones dropped), or None."""
        newest = None
        deadline = time.monotonic() + self.timeout
        while True:
            frames = self._syncer.poll_for_frames()
            if frames:
                newest = self._pair(frames) or newest
                continue
            if newest is not None or not wait or time.monotonic() > deadline:
                return newest
            ok, frames = self._syncer.try_wait_for_frames(50)
            if ok:
                newest = self._pair(frames) or newest

    def _next_recorded(self, timeout_ms: int):
        """The recording's next pair, or None at its end (after the last frame, one short wait for
        what the syncer still holds)."""
        while not self._ended:
            at_end = self._playback.get_position() >= self._duration_ns - 1
            ok, frames = self._syncer.try_wait_for_frames(30 if at_end else timeout_ms)
            if not ok:
                self._ended = True
                break
            frames = self._pair(frames)
            if frames is not None:
                self._last_number = frames.get_depth_frame().get_frame_number()
                return frames
        return None

    def _next_replayed(self, wait: bool):
        """The recording's newest pair due by the robot's clock (None: none newly due)."""
        timeout_ms = int(1000 * self.timeout)
        if self._replay_t0 is None:
            first = self._next_recorded(timeout_ms)
            if first is None:
                return None
            self._replay_t0, self._replay_ts0 = self.clock(), first.get_timestamp() / 1000.0
            self._pending = self._next_recorded(timeout_ms)
            return first
        due = None
        elapsed = self.clock() - self._replay_t0
        while self._pending is not None and self._pending.get_timestamp() / 1000.0 - self._replay_ts0 <= elapsed + 1e-6:
            due, self._pending = self._pending, self._next_recorded(timeout_ms)
        return due

    def _stamp(self, frames) -> float:
        """The pair's capture time on the robot's clock (see the module's "Clock")."""
        rs = self.rs
        ts = frames.get_timestamp() / 1000.0
        if self.bag is not None:
            return self._replay_t0 + (ts - self._replay_ts0)
        domain = frames.get_frame_timestamp_domain()
        if domain in (rs.timestamp_domain.global_time, rs.timestamp_domain.system_time):
            return self.clock() - (self.wall_clock() - ts)
        arrival_offset = self.clock() - ts
        if self._hw_offset is None or ts < self._hw_last:  # first frame, or the hardware counter wrapped
            self._hw_offset = arrival_offset
        self._hw_offset = min(self._hw_offset, arrival_offset)
        self._hw_last = ts
        return ts + self._hw_offset

    def _frame(self, frames) -> RealSenseFrame:
        stamp = self._stamp(frames)
        depth_raw = frames.get_depth_frame()
        self._last_number = depth_raw.get_frame_number()
        depth_intr = _pinhole(depth_raw.get_profile())
        color_intr = _pinhole(frames.get_color_frame().get_profile())
        aligned = self._align.process(frames)
        depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        units = depth.as_depth_frame().get_units()
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(units)
        rgb = np.asanyarray(color.get_data())
        if self.bag is not None and self._bgr:
            rgb = rgb[..., ::-1]
        if self.mode.align_to == "depth":
            image_to_depth = (np.eye(3), np.zeros(3))
            intrinsics = depth_intr
        else:
            r, t = self._depth_to_color
            image_to_depth = (r.T, -r.T @ t)
            intrinsics = color_intr
        domain = str(frames.get_frame_timestamp_domain()).split(".")[-1]
        return RealSenseFrame(depth_m, rgb, stamp, int(self._last_number), float(frames.get_timestamp()), domain,
                              intrinsics, image_to_depth, depth_intr, color_intr, self._depth_to_color,
                              depth, self._pointcloud, (frames, aligned, color))

    def read(self) -> RealSenseFrame | None:
        """The newest frame pair not given before (None: nothing new since the last read). Never waits
        for a live camera; a replay gives the pair due by the robot's clock."""
        if self.closed:
            raise CameraError(f"{self.name}: read after close()")
        frames = self._next_replayed(False) if self.bag is not None else self._next_live(False)
        if frames is None:
            return None
        self._last = self._frame(frames)
        return self._last

    def wait(self) -> RealSenseFrame:
        """The first (or next) frame pair, waiting up to ``timeout``; one line if none comes."""
        if self._last is not None and self.bag is not None:
            return self._last
        frames = self._next_replayed(True) if self.bag is not None else self._next_live(True)
        if frames is None:
            what = f"{self.bag} holds no depth + RGB frame pair" if self.bag is not None else \
                f"no depth + RGB frames from {self.name} within {self.timeout:g} s (USB 2 port? cable?)"
            raise CameraError(what)
        self._last = self._frame(frames)
        return self._last

    @property
    def last(self) -> RealSenseFrame | None:
        """The last pair given."""
        return self._last

    def close(self) -> None:
        """Stop streaming and finish a recording (idempotent)."""
        if self.closed:
            return
        self.closed = True
        for sensor in self._sensors:
            for step in (sensor.stop, sensor.close):
                try:
                    step()
                except RuntimeError:
                    pass
        self._sensors = []
        self._last = None
        self._recorder = None  # the recorder writes its file as it is released

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _first_line(err: Exception) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


# ---------------------------------------------------------------------------------------- software device

class SoftwareD435:
    """An ``rs.software_device`` posing as a D435i: a depth sensor (z16, ``depth_units``) and an RGB
    sensor (rgb8), one mode each at ``fps``, with the given intrinsics and depth → colour extrinsics,
    and a matcher that pairs depth with RGB. ``push`` feeds one pair; ``device`` goes to
    ``RealSenseCamera(device=...)``. ``extra_modes``: further (width, height, fps) depth and RGB
    modes it offers (never pushed)."""

    def __init__(self, depth: Pinhole = NOMINAL_D435I_DEPTH, color: Pinhole = NOMINAL_D435I_COLOR,
                 depth_to_color: tuple[np.ndarray, np.ndarray] = NOMINAL_D435I_DEPTH_TO_COLOR, fps: int = 60,
                 depth_units: float = 0.001, name: str = "Intel RealSense D435I", serial: str = "000000000001",
                 extra_modes: tuple[tuple[int, int, int], ...] = ()):
        rs = self.rs = import_realsense()
        self.depth_intrinsics, self.color_intrinsics, self.fps = depth, color, fps
        self.depth_units = float(depth_units)
        dev = self.device = rs.software_device()
        dev.register_info(rs.camera_info.name, name)
        dev.register_info(rs.camera_info.serial_number, serial)
        self._depth_sensor = dev.add_sensor("Stereo Module")
        self._color_sensor = dev.add_sensor("RGB Camera")
        self._depth_sensor.add_read_only_option(rs.option.depth_units, self.depth_units)
        uid = 0
        self.depth_profile = self._add(self._depth_sensor, rs.stream.depth, rs.format.z16, 2, depth, fps, uid)
        self.color_profile = self._add(self._color_sensor, rs.stream.color, rs.format.rgb8, 3, color, fps, uid + 1)
        for k, (w, h, f) in enumerate(extra_modes):
            self._add(self._depth_sensor, rs.stream.depth, rs.format.z16, 2, Pinhole(w, h, depth.fx * w / depth.width,
                      depth.fy * h / depth.height, (w - 1) / 2, (h - 1) / 2), f, 2 + 2 * k)
            self._add(self._color_sensor, rs.stream.color, rs.format.rgb8, 3, Pinhole(w, h, color.fx * w / color.width,
                      color.fy * h / color.height, (w - 1) / 2, (h - 1) / 2), f, 3 + 2 * k)
        r, t = (np.asarray(a, dtype=np.float64) for a in depth_to_color)
        self.depth_to_color = (r, t)
        ext = rs.extrinsics()
        ext.rotation = r.T.reshape(-1).tolist()  # column-major
        ext.translation = t.tolist()
        self.depth_profile.register_extrinsics_to(self.color_profile, ext)
        dev.create_matcher(rs.matchers.dlr_c)
        self._number = 0

    def _add(self, sensor, stream, fmt, bpp: int, k: Pinhole, fps: int, uid: int):
        rs = self.rs
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = k.width, k.height, k.fx, k.fy, k.ppx, k.ppy
        intr.model = rs.distortion.brown_conrady if stream == rs.stream.depth else rs.distortion.inverse_brown_conrady
        intr.coeffs = [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = stream, 0, uid, k.width, k.height, \
            fps, bpp, fmt
        vs.intrinsics = intr
        return sensor.add_video_stream(vs).as_video_stream_profile()

    def z16(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W) planar depth, m (NaN / inf / ≤ 0: no return) → the device's z16 counts (uint16 counts
        are taken as they are)."""
        if isinstance(depth_m, np.ndarray) and depth_m.dtype == np.uint16:
            return depth_m
        d = np.asarray(depth_m, dtype=np.float64)
        ok = np.isfinite(d) & (d > 0)
        return np.where(ok, np.clip(np.round(np.where(ok, d, 0) / self.depth_units), 0, 65535), 0).astype(np.uint16)

    def push(self, depth_m: np.ndarray, rgb: np.ndarray, timestamp_ms: float, domain: str = "global_time") -> int:
        """Feed one depth (H, W) m (or uint16 z16 counts, ``z16``) + RGB (H, W, 3) uint8 pair stamped
        ``timestamp_ms`` in ``domain``; its frame number is returned. One-line ``ValueError`` on a shape
        that is not the streams'."""
        rs = self.rs
        d, c = self.depth_intrinsics, self.color_intrinsics
        depth_m, rgb = np.asarray(depth_m), np.asarray(rgb)
        if depth_m.shape != (d.height, d.width):
            raise ValueError(f"SoftwareD435.push: depth shape {depth_m.shape}, the depth stream is "
                             f"({d.height}, {d.width})")
        if rgb.shape != (c.height, c.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"SoftwareD435.push: rgb {rgb.dtype} {rgb.shape}, the RGB stream is uint8 "
                             f"({c.height}, {c.width}, 3)")
        number = self._number
        self._number += 1
        dom = getattr(rs.timestamp_domain, domain)
        for sensor, profile, pixels, bpp in ((self._depth_sensor, self.depth_profile, self.z16(depth_m), 2),
                                             (self._color_sensor, self.color_profile, np.ascontiguousarray(rgb), 3)):
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = pixels, pixels.shape[1] * bpp, bpp
            f.timestamp, f.domain, f.frame_number, f.profile = float(timestamp_ms), dom, number, profile
            if bpp == 2:
                f.depth_units = self.depth_units
            sensor.on_video_frame(f)
        return number


class SoftwarePlayback(RealSenseCamera):
    """A ``RealSenseCamera`` on a ``SoftwareD435`` that streams by itself, as a connected camera does:
    the (depth, RGB) pairs of ``frames`` — an ``.npz`` file or a mapping with ``depth`` (N, H, W) m or
    z16 counts and ``rgb`` (N, H, W, 3) uint8, of the intrinsics ``depth`` and ``color`` — played in a
    loop from a thread of its own, one pair every 1/``fps`` s of the robot's ``clock``, each stamped
    with the wall clock's time of its push (a D435's global-time domain). The latency bench and the
    tests run the camera path on it without a camera; its arguments are a file name and plain data,
    so a camera process can open it (``CameraProcess(partial(SoftwarePlayback, FILE, depth, color))``).
    ``pushed``: pairs pushed so far."""

    def __init__(self, frames, depth: Pinhole, color: Pinhole, fps: int = 60, clock=time.monotonic,
                 wall_clock=time.time, timeout: float = 5.0):
        if isinstance(frames, (str, Path)):
            with np.load(frames) as f:
                frames = {"depth": f["depth"], "rgb": f["rgb"]}
        self.software = SoftwareD435(depth, color, fps=fps)
        self._depth = [self.software.z16(d) for d in frames["depth"]]  # the counts once, not per push
        self._rgb = [np.ascontiguousarray(c) for c in frames["rgb"]]
        if not self._depth or len(self._depth) != len(self._rgb):
            raise ValueError(f"SoftwarePlayback: {len(self._depth)} depth and {len(self._rgb)} RGB frames (expected "
                             "as many of each, at least one)")
        super().__init__(RealSenseMode(depth.width, depth.height, fps, color.width, color.height),
                         device=self.software.device, clock=clock, wall_clock=wall_clock, timeout=timeout)
        self.pushed = 0
        self._stop_feed = threading.Event()
        self._feeder = threading.Thread(target=self._feed, name="software-d435", daemon=True)
        self._feeder.start()

    def _feed(self) -> None:
        period, due = 1.0 / self.software.fps, float(self.clock())
        while not self._stop_feed.is_set():
            now = float(self.clock())
            if now >= due:
                k = self.pushed % len(self._depth)
                self.software.push(self._depth[k], self._rgb[k], self.wall_clock() * 1e3)
                self.pushed += 1
                due = max(due + period, now)  # behind (a stalled clock's jump): one pair now, not a burst
            self._stop_feed.wait(0.0005)

    def close(self) -> None:
        self._stop_feed.set()
        if self._feeder.is_alive() and self._feeder is not threading.current_thread():
            self._feeder.join(timeout=1.0)
        super().close()


# ---------------------------------------------------------------------------------------- the head camera

STAT_FIELDS = ("pairs", "latency_sum_s", "latency_max_s", "first_stamp", "last_stamp", "read_align_ms",
               "segment_ms", "reproject_ms")
"""The head camera's running totals over the frame pairs it processed after the first (one float64
vector, so a camera process can keep them in shared memory): pairs, capture-to-result latency sum
and worst (s, the robot's clock), the first and last capture stamps, and each stage's time summed (ms)."""


def camera_summary(totals: np.ndarray) -> dict[str, float]:
    """The console's and the bench's view of ``STAT_FIELDS`` totals: frame pairs, frame rate (per s of
    capture time), latency mean and worst (ms), and each stage's mean time (ms)."""
    t = dict(zip(STAT_FIELDS, (float(v) for v in totals), strict=True))
    n = t["pairs"]
    span = t["last_stamp"] - t["first_stamp"]
    out = {"frame_pairs": int(n), "frame_rate_hz": (n - 1) / span if n > 1 and span > 0 else 0.0,
           "latency_mean_ms": 1e3 * t["latency_sum_s"] / n if n else 0.0, "latency_worst_ms": 1e3 * t["latency_max_s"]}
    out.update({key: t[key] / n if n else 0.0 for key in STAT_FIELDS[5:]})
    return out


class _HeadCameraView:
    """What ``HeadCamera`` and ``CameraProcess`` give beside their frames, from ``totals_now()`` (a copy of
    the running totals) and ``name``, ``trained``, ``mount``, ``calibration``."""

    def summary(self) -> dict[str, float]:
        """``camera_summary`` of the totals so far."""
        return camera_summary(self.totals_now())

    def coverage(self, depths=(1.0, 2.0, 3.0), min_range: float = 0.3) -> list[Coverage]:
        """Which part of the trained field of view this camera's depth and RGB both see (its own
        calibration, this mount), at planar depths ``depths`` m."""
        depth, color, d2c = self.calibration
        return field_coverage(self.trained, [(depth, self.mount, (np.eye(3), np.zeros(3))), (color, self.mount, d2c)],
                              depths, min_range)

    def coverage_line(self, depth: float = 2.0) -> str:
        """One line for the console: how much of the trained view this camera covers at ``depth`` m."""
        cov = self.coverage((depth,))[0]
        line = (f"camera: {self.name} on mount {self.mount.name} sees {100 * cov.fraction:.0f} % of the trained "
                f"camera's field of view at {depth:g} m")
        if cov.fraction < 0.5:
            line += " (the policy sees no ball outside it: docs/camera.md, 'Mounts and coverage')"
        return line


class HeadCamera(_HeadCameraView):
    """The G1's head camera as the deploy loop takes it: ``camera()`` → (depth (H', W') m, ball mask
    (H', W') bool, stamp s), the image of the camera the policy was trained with.

    Per new frame pair: ``segmenter`` (default ``ColorSegmenter(("orange",))``) on the aligned RGB
    and depth → the mask's 3-D points (the SDK's point cloud) → ``Reprojector`` into the trained
    camera at (9k·m, 16k·m): k the perception node's pooling factor (``factor``; None: from
    ``meta_depth`` and ``gates``), m = ``oversample`` (None: from the real camera's focal length,
    ``oversample_for``). The perception node then reduces it by ball coverage to (9k, 16k), pools
    and gates it. Where the real camera does not see, the image has no return (far). Between frame
    pairs the last result is given again with its stamp (the node calls it a repeat, and a stale
    one once it is old). ``timings``: the last pair's stage times, ms (read + align, segment,
    reproject); ``totals`` (``STAT_FIELDS``) and ``summary()``: over all pairs since the first.

    Where the work runs: by default inside ``camera()``, i.e. in the control step. ``threaded``
    (``start``): on a thread of its own, and ``camera()`` gives the newest finished result at once,
    with its capture stamp (the node's staleness gate still acts). The SDK's alignment and point
    cloud hold Python's GIL while they run, so a thread still delays the control step by most of
    their time; ``CameraProcess`` (``deploy/camera_process.py``) runs this class in a process of
    its own instead. An error on the thread is raised by the next ``camera()``.
    """

    def __init__(self, source: RealSenseCamera, meta_depth: dict, mount: CameraMount | None = None,
                 segmenter: BallSegmenter | None = None, gates: GateConfig | None = None,
                 oversample: int | None = None, threaded: bool = False, factor: int | None = None):
        self.source = source
        self.name: str = source.name
        """The camera, as ``describe`` names it."""
        self.mount = mount or MOUNTS["g1_head_d435i"]
        self.segmenter = segmenter or ColorSegmenter(("orange",))
        if factor is None:
            from pacman_rl.deploy.perception_node import pool_factor  # imports torch: a camera process passes k

            factor = pool_factor(meta_depth, gates)
        self.factor = int(factor)
        self.trained = TrainedCamera.from_meta(meta_depth, self.factor)
        self.clock = getattr(source, "clock", time.monotonic)
        first = source.wait()
        self.oversample = oversample or oversample_for(min(first.intrinsics.fx, first.intrinsics.fy), self.trained)
        self.image_camera = self.trained.scaled(self.oversample)
        """The trained camera at the resolution given to the perception node."""
        self.reproject = Reprojector(self.mount, self.image_camera, first.image_to_depth)
        self.calibration = (first.depth_intrinsics, first.color_intrinsics, first.depth_to_color)
        """The camera's (depth intrinsics, RGB intrinsics, (R, t) RGB ← depth), from the device."""
        self.timings: dict[str, float] = {}
        self.totals = np.zeros(len(STAT_FIELDS))
        """Running totals over the frame pairs processed after the first (``STAT_FIELDS``)."""
        self.frames = 0
        """Frame pairs processed (the first, read at start, included)."""
        self._last = self._process(first)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self.thread: threading.Thread | None = None
        if threaded:
            self.start()

    def start(self) -> None:
        """Process frame pairs on a thread of their own from now on (see the class docstring)."""
        if self.thread is None:
            self.thread = threading.Thread(target=self._run, name="head-camera", daemon=True)
            self.thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                if self.poll() is None:
                    self._stop.wait(0.001)  # nothing new: look again in a millisecond
        except BaseException as err:  # noqa: BLE001 - handed to the control thread's next camera() call
            self._error = err

    def poll(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Read the newest new frame pair and process it: its result, or None if no pair is new. Adds
        the pair to ``totals`` (its latency: capture to result, on the source's clock)."""
        t0 = time.perf_counter()
        frame = self.source.read()
        if frame is None:
            return None
        t1 = time.perf_counter()
        result = self._process(frame)
        self.timings["read_align_ms"] = 1e3 * (t1 - t0)
        latency = float(self.clock()) - frame.stamp
        with self._lock:
            self._last = result
            t = self.totals
            if t[0] == 0:
                t[3] = frame.stamp
            t[0] += 1
            t[1] += latency
            t[2] = max(t[2], latency)
            t[4] = frame.stamp
            for k, key in enumerate(STAT_FIELDS[5:], start=5):
                t[k] += self.timings.get(key, 0.0)
        return result

    def totals_now(self) -> np.ndarray:
        """A copy of ``totals``."""
        with self._lock:
            return self.totals.copy()

    def _process(self, frame: RealSenseFrame):
        t0 = time.perf_counter()
        mask = self.segmenter(frame.rgb, frame.depth_m)
        mask = np.asarray(mask)
        if mask.shape != frame.depth_m.shape:
            raise CameraError(f"segmenter {type(self.segmenter).__name__}: mask shape {mask.shape}, expected "
                              f"{frame.depth_m.shape} (the aligned image)")
        t1 = time.perf_counter()
        ball = np.flatnonzero(mask.astype(bool, copy=False))  # a gather by index: 7× faster than by mask
        points = frame.points().reshape(-1, 3)[ball] if ball.size else np.zeros((0, 3), np.float32)
        depth = self.reproject(points)  # pixels without depth deproject to z = 0: dropped there
        t2 = time.perf_counter()
        self.timings = {"segment_ms": 1e3 * (t1 - t0), "reproject_ms": 1e3 * (t2 - t1)}
        self.frames += 1
        return depth, np.isfinite(depth), frame.stamp

    def __call__(self) -> tuple[np.ndarray, np.ndarray, float]:
        if self.thread is not None:
            if self._error is not None:
                raise self._error
            with self._lock:
                return self._last
        self.poll()
        return self._last

    def close(self) -> None:
        """Stop the thread (if any), then the camera."""
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=2.0)
        self.source.close()


__all__ = ["CameraError", "RealSenseMode", "RealSenseCamera", "RealSenseFrame", "SoftwareD435", "SoftwarePlayback",
           "HeadCamera", "STAT_FIELDS", "camera_summary",
           "select_device", "find_profile", "import_realsense", "PRODUCTS"]
