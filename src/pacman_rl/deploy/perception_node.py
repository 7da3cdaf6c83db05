"""The deploy-side perception node: raw depth + a tracker's ball mask → the policy's 16 × 9 frame.

Owns the conservative gates of SPEC §11 and the reduction of a camera image of any resolution to
the frame training produced: keep the depth of mask pixels, the far plane elsewhere; downsample to
(9k, 16k); low-percentile pool k × k blocks; normalise. The pooling and normalisation are training's
own functions (``envs.perception.pool_low_percentile`` / ``normalize_depth``), so a (36, 64) input
with k = 4 gives bit for bit what training's ``supersample=4`` path gives. This module does not
segment (``deploy/segmenter.py`` does), does not stack frames (``deploy/observation.py`` does) and
never raises on a valid-shaped input: every decision is a ``GateReport``.

Gates, in order (the first that fires decides):
1. stale stream: the frame's timestamp is older than ``stale_after`` relative to ``now`` → hold the
   last output frame and flag ``stale`` (all-far once the hold exceeds ``stale_far_after``);
2. missing track (no mask, empty mask, or no valid depth under it) → all-far;
3. distance-aware size check: a mask taller than a ball of ``max_ball_radius`` at its measured
   range → all-far (a person, a door edge, a table);
4. optional looming gate: a cluster whose mean depth is not closing faster than
   ``looming_min_speed`` → all-far;
5. accepted: the masked depth is pooled with a low percentile, which also drops flying pixels.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from pacman_rl.contract import FRAME_H, FRAME_W, normalize_depth, pool_low_percentile


@dataclass
class GateConfig:
    """Thresholds of the perception node's gates (SPEC §11). Distances in m, times in s."""

    max_ball_radius: float = 0.125
    """Largest ball radius the size check allows, m (training draws radii from U[0.075, 0.125])."""
    size_tolerance: float = 1.5
    """A mask may be this many times taller than the pinhole height of a ``max_ball_radius`` ball at
    its measured range (covers tracker mask bloat, motion blur and off-axis stretch)."""
    size_slack_px: int = 3
    """Extra pixels allowed on top of ``size_tolerance`` (mask edges at small sizes)."""
    pool_factor: int | None = None
    """Deploy pooling factor k (frame downsampled to 9k × 16k, then k × k low-percentile pooled).
    None: the policy's ``supersample`` when > 1, else 4 — a real mask needs pooling to reject flying
    pixels even where training rendered 16 × 9 directly."""
    mask_coverage: float = 0.5
    """When downsampling, a (9k, 16k) cell counts as ball if at least this fraction of its source
    pixels are (valid-depth) mask pixels; its depth is the mean depth of those pixels only (never a
    blend with the far plane)."""
    looming: bool = False
    """Enable the looming gate (a thrown ball approaches; a static ball-coloured object does not)."""
    looming_min_speed: float = 1.0
    """The cluster's mean depth must be closing faster than this, m/s (thrown balls close at 4–8)."""
    looming_max_speed: float = 25.0
    """A faster apparent closing is a jump between objects, not a ball: rejected, history restarted."""
    looming_window: float = 0.1
    """Closing speed is the least-squares slope of mean depth over the accepted-size frames of the
    last this many seconds."""
    looming_min_frames: int = 3
    """Frames needed in the window before the looming gate can accept (until then: rejected)."""
    stale_after: float = 0.1
    """A frame whose timestamp is older than this relative to ``now`` is stale, s (5 control steps)."""
    stale_far_after: float | None = 0.5
    """After holding for this long past ``stale_after``, output all-far instead of the held frame, s
    (a ball's whole flight lasts ~0.5 s; None holds forever as SPEC §11 states)."""

    def __post_init__(self):
        if self.max_ball_radius <= 0 or self.size_tolerance <= 0 or self.stale_after <= 0:
            raise ValueError("GateConfig: max_ball_radius, size_tolerance and stale_after must be > 0")
        if self.pool_factor is not None and self.pool_factor < 1:
            raise ValueError(f"GateConfig.pool_factor: {self.pool_factor}, expected None or ≥ 1")
        if not 0.0 < self.mask_coverage <= 1.0:
            raise ValueError(f"GateConfig.mask_coverage: {self.mask_coverage}, expected in (0, 1]")
        if self.looming_min_frames < 2:
            raise ValueError(f"GateConfig.looming_min_frames: {self.looming_min_frames}, expected ≥ 2")


def pool_factor(meta_depth: dict, gates: GateConfig | None = None) -> int:
    """The deploy pooling factor k of a policy's ``depth`` block: ``gates.pool_factor`` if set, else the
    policy's ``supersample`` when > 1, else 4 (the node reduces its input to (9k, 16k) first)."""
    if gates is not None and gates.pool_factor:
        return int(gates.pool_factor)
    trained_k = int(meta_depth.get("supersample", 1))
    return trained_k if trained_k > 1 else 4


@dataclass
class GateReport:
    """What the node decided about one input, and the numbers it decided on."""

    accepted: bool
    """The output frame carries this input's ball (False: all-far or a held frame)."""
    reason: str
    """ok | no_track | no_depth | too_tall | looming_pending | not_looming | depth_jump | repeat |
    stale_hold | stale_far."""
    mask_px_height: int = 0
    """Rows spanned by mask pixels with valid depth, in input pixels."""
    expected_px_height: float = float("nan")
    """Pinhole height of a ``max_ball_radius`` ball at ``range_m``, input pixels."""
    mean_depth: float = float("nan")
    """Mean depth of the mask pixels with valid depth, m (the looming gate's signal)."""
    range_m: float = float("nan")
    """Median depth of those pixels, m (the size check's range: robust to edge pixels)."""
    closing_speed: float = float("nan")
    """−d(mean depth)/dt over the looming window, m/s (NaN when not computed)."""
    ball_cells: int = 0
    """Cells of the output 16 × 9 frame that read nearer than far."""
    stale: bool = False
    """The input's timestamp was older than ``stale_after``."""
    age: float = 0.0
    """now − stamp, s."""


class PerceptionNode:
    """Raw sensor data → the policy's normalised (9, 16) depth frame, with the SPEC §11 gates.

    ``meta_depth`` is ``policy.json["depth"]`` (width, height, near, far, fovy, pitch, supersample,
    pool_percentile). The input depth image must span the camera field of view the policy was
    trained with (vertical ``fovy``); crop a wider camera before calling. Any resolution works: the
    image is reduced to (9k, 16k) first (aspect differences of a few pixels are absorbed).
    """

    def __init__(self, meta_depth: dict, gates: GateConfig | None = None):
        self.gates = gates or GateConfig()
        self.near, self.far = float(meta_depth["near"]), float(meta_depth["far"])
        self.fovy = math.radians(float(meta_depth["fovy"]))
        if (int(meta_depth.get("width", FRAME_W)), int(meta_depth.get("height", FRAME_H))) != (FRAME_W, FRAME_H):
            raise ValueError(f"policy depth frame {meta_depth.get('width')}×{meta_depth.get('height')}, "
                             f"this node builds {FRAME_W}×{FRAME_H}")
        self.factor = pool_factor(meta_depth, self.gates)
        self.percentile = float(meta_depth["pool_percentile"])
        self._far_frame = np.ones((FRAME_H, FRAME_W), dtype=np.float32)
        self.reset()

    def reset(self) -> None:
        """Forget the held frame, the looming history and the last timestamp."""
        self.last_frame = self._far_frame.copy()
        """(9, 16) the last output frame, normalised."""
        self._last_stamp = -math.inf
        self._looming: deque[tuple[float, float]] = deque()

    def warm_up(self, shape: tuple[int, int]) -> None:
        """Run the accepting path once on a synthetic ball of an (H, W) image, then forget it: the
        first calls of the pooling and resizing kernels take milliseconds (8 ms seen here), which
        belongs at start-up, not inside a control step."""
        depth = np.full(shape, np.inf)
        mask = np.zeros(shape, dtype=bool)
        h, w = shape
        depth[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1] = 2.0
        mask[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1] = True
        for k in range(2):
            self.process(depth, mask, 0.02 * k, now=0.02 * k)
        self.reset()

    # ------------------------------------------------------------------ pure steps

    def expected_px_height(self, range_m: float, image_height: int) -> float:
        """Pinhole image height, px, of a ``max_ball_radius`` ball at planar depth ``range_m``."""
        focal_px = (image_height / 2.0) / math.tan(self.fovy / 2.0)
        return 2.0 * self.gates.max_ball_radius / max(range_m, 1e-3) * focal_px

    def downsample(self, masked_m: np.ndarray, ball: np.ndarray) -> np.ndarray:
        """(H, W) masked depth (far off the ball) and its ball mask → (9k, 16k) masked depth, m.

        Same size: unchanged (bit-exact path). Shrinking: ``INTER_AREA`` of the mask gives each
        cell's ball coverage and of mask·depth its ball-only mean depth; cells with coverage ≥
        ``mask_coverage`` keep that depth, the rest read far. Enlarging: ``INTER_NEAREST``.
        """
        out_h, out_w = FRAME_H * self.factor, FRAME_W * self.factor
        h, w = masked_m.shape
        if (h, w) == (out_h, out_w):
            return masked_m
        if h < out_h or w < out_w:
            return cv2.resize(masked_m, (out_w, out_h), interpolation=cv2.INTER_NEAREST)
        cover = cv2.resize(ball.astype(np.float32), (out_w, out_h), interpolation=cv2.INTER_AREA)
        depth_sum = cv2.resize(np.where(ball, masked_m, 0.0).astype(np.float32), (out_w, out_h),
                               interpolation=cv2.INTER_AREA)
        keep = cover >= self.gates.mask_coverage
        mean = np.divide(depth_sum, cover, out=np.full_like(depth_sum, self.far), where=cover > 0)
        return np.where(keep, mean, np.float32(self.far)).astype(np.float32)

    def pool(self, masked_m: np.ndarray) -> np.ndarray:
        """(9k, 16k) masked depth, m → (9, 16) normalised frame, training's functions."""
        pooled = pool_low_percentile(np.asarray(masked_m, dtype=np.float32)[None], self.factor, self.percentile)
        return normalize_depth(pooled, self.near, self.far)[0]

    def _closing_speed(self, stamp: float, mean_depth: float) -> tuple[float, int]:
        """Append (stamp, mean depth); least-squares −slope over the window and the sample count."""
        hist = self._looming
        hist.append((stamp, mean_depth))
        while hist and stamp - hist[0][0] > self.gates.looming_window:
            hist.popleft()
        if len(hist) < 2:
            return float("nan"), len(hist)
        t = np.array([s for s, _ in hist])
        d = np.array([m for _, m in hist])
        t = t - t.mean()
        denom = float((t * t).sum())
        if denom <= 0.0:
            return float("nan"), len(hist)
        return -float((t * (d - d.mean())).sum() / denom), len(hist)

    # ------------------------------------------------------------------ the node

    def _output(self, frame: np.ndarray, report: GateReport) -> tuple[np.ndarray, GateReport]:
        report.ball_cells = int((frame < 1.0).sum())
        return frame, report

    def _reject(self, report: GateReport, reason: str, forget: bool = True) -> tuple[np.ndarray, GateReport]:
        report.accepted, report.reason = False, reason
        if forget:
            self._looming.clear()
        self.last_frame = self._far_frame.copy()
        return self._output(self.last_frame.copy(), report)

    def process(self, depth_m: np.ndarray, mask: np.ndarray | None, stamp: float,
                now: float | None = None) -> tuple[np.ndarray, GateReport]:
        """One camera frame → ((9, 16) float32 normalised frame, report).

        ``depth_m``: (H, W) planar depth, m; NaN, ±inf and ≤ 0 mean no return. ``mask``: (H, W)
        bool ball mask from the tracker, or None when the track is missing/lost. ``stamp``: the
        frame's capture time, s; ``now``: the caller's clock on the same base (None: not checked
        for staleness). Raises ``ValueError`` (one line) only on a non-2-D depth image or a mask
        whose shape differs from the depth image's — a wiring error, not a runtime condition.
        """
        depth_m = np.asarray(depth_m)
        if depth_m.ndim != 2:
            raise ValueError(f"perception node: depth image shape {depth_m.shape}, expected (H, W)")
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != depth_m.shape:
                raise ValueError(f"perception node: mask shape {mask.shape} ≠ depth shape {depth_m.shape} "
                                 "(the tracker must run on the depth-aligned image)")
            mask = mask.astype(bool, copy=False)
        g = self.gates
        stamp = float(stamp)
        report = GateReport(accepted=False, reason="")
        report.age = 0.0 if now is None else float(now) - stamp

        # 1. staleness: hold the last frame (all-far once held too long)
        if now is not None and report.age > g.stale_after:
            report.stale = True
            held_for = report.age - g.stale_after
            if g.stale_far_after is not None and held_for > g.stale_far_after:
                return self._reject(report, "stale_far")
            report.reason = "stale_hold"
            return self._output(self.last_frame.copy(), report)
        if stamp <= self._last_stamp:  # the same frame again: nothing new to gate
            report.reason = "repeat"
            return self._output(self.last_frame.copy(), report)
        self._last_stamp = stamp

        # 2. a track with depth
        if mask is None or not mask.any():
            return self._reject(report, "no_track")
        valid = np.isfinite(depth_m) & (depth_m > 0.0)
        ball = mask & valid
        if not ball.any():
            return self._reject(report, "no_depth")
        ball_depth = depth_m[ball].astype(np.float64)
        report.mean_depth = float(ball_depth.mean())
        report.range_m = float(np.median(ball_depth))
        rows = np.flatnonzero(ball.any(axis=1))
        report.mask_px_height = int(rows[-1] - rows[0] + 1)

        # 3. distance-aware size check
        report.expected_px_height = self.expected_px_height(report.range_m, depth_m.shape[0])
        if report.mask_px_height > g.size_tolerance * report.expected_px_height + g.size_slack_px:
            return self._reject(report, "too_tall")

        # 4. looming
        if g.looming:
            report.closing_speed, n = self._closing_speed(stamp, report.mean_depth)
            if n < g.looming_min_frames or math.isnan(report.closing_speed):
                return self._reject(report, "looming_pending", forget=False)
            if report.closing_speed > g.looming_max_speed:
                self._looming.clear()
                self._looming.append((stamp, report.mean_depth))
                return self._reject(report, "depth_jump", forget=False)
            if report.closing_speed < g.looming_min_speed:
                return self._reject(report, "not_looming", forget=False)

        # 5. accepted: masked depth → (9k, 16k) → low-percentile pool → normalise
        masked = np.where(ball, depth_m, self.far).astype(np.float32)
        frame = self.pool(self.downsample(masked, ball))
        report.accepted, report.reason = True, "ok"
        self.last_frame = frame
        return self._output(frame.copy(), report)
