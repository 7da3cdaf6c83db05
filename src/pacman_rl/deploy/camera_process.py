"""The head camera in a process of its own: ``CameraProcess`` runs a ``HeadCamera`` (read, align,
segment, reproject) in a child process and hands the control step its newest result through shared
memory.

Why a process: on a thread, the camera path still costs the control step most of its time, since
pyrealsense2's alignment and point cloud hold Python's GIL while they run (``bench_deploy.py
--camera realsense``: 4.7 ms a step on a thread, 6.8 ms inline, on one core). In a process, on a
core of its own, the control step pays only for copying one small image.

The hand-over: one slot in shared memory (``multiprocessing`` raw arrays, made before the child
starts) holds the newest result: the reprojected depth image (9k·m, 16k·m) float32, its capture
stamp, a sequence number and the camera's running totals (``realsense.STAT_FIELDS``). The child
writes it under a lock; ``camera()`` takes the lock without waiting, and when the child holds it
(for the microseconds of one copy) gives the result it had, one frame older, so a step never waits
for the camera. The mask is the depth's finite pixels, as ``HeadCamera`` gives it.

The clock: stamps are on the robot's clock. ``time.monotonic`` (the G1's) is one clock for every
process. Any other clock (the simulated G1's time in a dry run) is mirrored to the child through
the slot: each ``camera()`` writes ``clock()`` there with the ``time.monotonic`` of the writing, and
the child's clock is that value plus the monotonic time since: the parent's clock where it runs in
real time (a dry run of ``realtime`` loop), ahead of it where it runs slower.

Errors: what the child cannot do (no camera, a bad recording, a segmenter that fails) comes back
as one line, raised as ``CameraError`` at start-up or by the next ``camera()``; a child that dies
without a word is reported by its exit code. This module, like ``realsense.py``, imports neither
torch nor a simulator, so the child starts in a fraction of a second.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from pacman_rl.deploy.realsense import STAT_FIELDS, CameraError, HeadCamera, _HeadCameraView
from pacman_rl.deploy.reprojection import MOUNTS, CameraMount, TrainedCamera
from pacman_rl.deploy.segmenter import BallSegmenter

# the slot's header (float64): what the child writes, what the parent mirrors, and the stop flag
_SEQ, _STAMP, _CLOCK, _CLOCK_AT, _STOP, _ERROR, _STATS = 0, 1, 2, 3, 4, 5, 6
_HEADER = _STATS + len(STAT_FIELDS)
START_TIMEOUT_S = 60.0
"""How long ``CameraProcess`` waits for the child's first frame pair (its own start, the camera's
opening and ``timeout``), s."""


def _camera_main(opener, meta_depth, mount, segmenter, factor, oversample, mirrored, cpus, header, image, lock,
                 conn) -> None:
    """The child: open the camera, make the ``HeadCamera``, say what it is, then keep the slot fed."""
    head = None
    try:
        if cpus:
            os.sched_setaffinity(0, cpus)
        hdr = np.frombuffer(header, dtype=np.float64)
        clock = time.monotonic
        if mirrored:
            def clock() -> float:  # the parent's clock as of its last camera() call, plus the time since
                return float(hdr[_CLOCK]) + (time.monotonic() - float(hdr[_CLOCK_AT]))
        head = HeadCamera(opener(clock=clock), meta_depth, mount, segmenter, oversample=oversample, factor=factor)
        h, w = head.image_camera.height, head.image_camera.width
        if h * w > len(image):
            raise CameraError(f"the camera's image ({h} x {w}) is larger than the slot made for it ({len(image)} px)")
        slot = np.frombuffer(image, dtype=np.float32)[: h * w].reshape(h, w)
        conn.send(("ready", {"name": head.name, "oversample": head.oversample, "image_camera": head.image_camera,
                             "calibration": head.calibration, "first": head._last}))
        while not hdr[_STOP]:
            result = head.poll()
            if result is None:
                time.sleep(0.0005)  # nothing new: look again in half a millisecond
                continue
            with lock:
                slot[...] = result[0]
                hdr[_STAMP] = result[2]
                hdr[_STATS:_HEADER] = head.totals
                hdr[_SEQ] += 1
    except BaseException as err:  # noqa: BLE001 - every failure goes back to the parent as one line
        text = str(err).strip().splitlines()
        line = text[0] if text else type(err).__name__
        if not isinstance(err, CameraError):  # the camera's own errors are one line already
            line = f"head camera process: {type(err).__name__}: {line}"
        try:
            conn.send(("error", line))
            np.frombuffer(header, dtype=np.float64)[_ERROR] = 1.0
        except (OSError, ValueError):
            pass
    finally:
        if head is not None:
            head.close()
        conn.close()


class CameraProcess(_HeadCameraView):
    """A ``HeadCamera`` in a process of its own; ``camera()`` → (depth (H', W') m, ball mask, stamp s)
    as ``HeadCamera`` gives it, the newest finished result at once (see the module's docstring).

    ``opener``: what opens the camera in the child, called there as ``opener(clock=clock)`` → a
    ``RealSenseCamera``; it must be picklable (a top-level class or ``functools.partial`` of one,
    e.g. ``partial(RealSenseCamera, mode, serial=...)``, ``partial(RealSenseCamera, bag=FILE)``,
    ``partial(SoftwarePlayback, FILE, depth, color)``). ``segmenter``: picklable too (``ColorSegmenter``
    is). ``clock``: the robot's clock (see the module's "clock"). ``cpus``: the cores the child may
    run on (None: the parent's); give it a core the control loop does not use. Waits up to
    ``start_timeout`` s for the child's first frame pair; a failure there is one ``CameraError``.
    """

    def __init__(self, opener: Callable[..., Any], meta_depth: dict, mount: CameraMount | None = None,
                 segmenter: BallSegmenter | None = None, gates=None, oversample: int | None = None,
                 clock: Callable[[], float] = time.monotonic, cpus: Iterable[int] | None = None,
                 start_timeout: float = START_TIMEOUT_S):
        from pacman_rl.deploy.perception_node import pool_factor

        self.mount = mount or MOUNTS["g1_head_d435i"]
        self.factor = pool_factor(meta_depth, gates)
        self.trained = TrainedCamera.from_meta(meta_depth, self.factor)
        self.clock = clock
        self.cpus = sorted(set(cpus)) if cpus is not None else None
        ctx = mp.get_context("spawn")  # never fork a process that holds torch's and the SDK's threads
        most = oversample or 4  # oversample_for's limit
        self._header = ctx.RawArray("d", _HEADER)
        self._image = ctx.RawArray("f", self.trained.height * most * self.trained.width * most)
        self._lock = ctx.Lock()
        self._hdr = np.frombuffer(self._header, dtype=np.float64)
        mirrored = clock is not time.monotonic
        self._mirror()
        self._conn, child_conn = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_camera_main, name="head-camera", daemon=True,
                                   args=(opener, meta_depth, self.mount, segmenter, self.factor, oversample, mirrored,
                                         self.cpus, self._header, self._image, self._lock, child_conn))
        self.process.start()
        child_conn.close()
        self.closed = False
        try:
            info = self._wait_ready(start_timeout)
        except BaseException:
            self.close()
            raise
        self.name: str = info["name"]
        self.oversample: int = info["oversample"]
        self.image_camera: TrainedCamera = info["image_camera"]
        """The trained camera at the resolution given to the perception node."""
        self.calibration = info["calibration"]
        """The camera's (depth intrinsics, RGB intrinsics, (R, t) RGB ← depth), from the device."""
        h, w = self.image_camera.height, self.image_camera.width
        self._slot = np.frombuffer(self._image, dtype=np.float32)[: h * w].reshape(h, w)
        self._seq = 0.0
        self._last = info["first"]
        self._checks = 0

    def _mirror(self) -> None:
        # the clock for the child: its value now and when (the child adds the time since); two 8-byte stores
        # the child may read between (off by one step's advance at worst, for one read)
        self._hdr[_CLOCK_AT] = time.monotonic()
        self._hdr[_CLOCK] = self.clock()

    def _wait_ready(self, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._mirror()  # a mirrored clock must move while the child waits for a frame
            if self._conn.poll(0.01):
                try:
                    kind, payload = self._conn.recv()
                except EOFError:
                    break
                if kind == "error":
                    raise CameraError(payload)
                return payload
            if not self.process.is_alive():
                break
        self.process.join(timeout=1.0)
        if self.process.exitcode is None:
            raise CameraError(f"head camera process: no frame pair within {timeout:g} s")
        raise CameraError(f"head camera process exited with code {self.process.exitcode} before its first frame pair "
                          "(its error is above; a script that starts one needs an `if __name__ == '__main__':` guard, "
                          "since the child imports the script's module)")

    def _raise_child_error(self) -> None:
        line = "head camera process: exited"
        if self._conn.poll(0.1):
            try:
                kind, payload = self._conn.recv()
                line = payload if kind == "error" else line
            except EOFError:
                pass
        raise CameraError(line)

    def __call__(self) -> tuple[np.ndarray, np.ndarray, float]:
        hdr = self._hdr
        self._mirror()
        if hdr[_ERROR]:
            self._raise_child_error()
        self._checks += 1
        if self._checks % 50 == 0 and not self.process.is_alive():  # once a second at 50 Hz
            code = self.process.exitcode
            raise CameraError(f"head camera process exited with code {code}")
        if hdr[_SEQ] != self._seq and self._lock.acquire(False):  # the child is writing: the last result
            try:
                self._seq = float(hdr[_SEQ])
                depth = self._slot.copy()
                stamp = float(hdr[_STAMP])
            finally:
                self._lock.release()
            self._last = (depth, np.isfinite(depth), stamp)
        return self._last

    def totals_now(self) -> np.ndarray:
        """The child's running totals (``STAT_FIELDS``), as of its last result."""
        with self._lock:
            return self._hdr[_STATS:_HEADER].copy()

    @property
    def frames(self) -> int:
        """Frame pairs processed (the first, read at start, included)."""
        return int(self.totals_now()[0]) + 1

    def close(self) -> None:
        """Stop the child (it closes the camera) and wait for it (idempotent)."""
        if getattr(self, "closed", True):
            return
        self.closed = True
        self._hdr[_STOP] = 1.0
        self.process.join(timeout=3.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=1.0)
        self._conn.close()

    def __enter__(self) -> CameraProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["CameraProcess", "START_TIMEOUT_S"]
