"""Ball segmentation for deployment: an RGB image + its aligned depth → a boolean ball mask.

Owns the segmenter interface (``BallSegmenter``), a weights-free colour segmenter (``ColorSegmenter``:
HSV ranges, morphology, largest blob, depth consistency) and the adapter point for a learned
tracker (``LearnedTrackerAdapter``). It decides only *which pixels are ball*; whether a mask is
plausible (size at range, looming, staleness) is the perception node's job
(``deploy/perception_node.py``), and it never touches depth values.

Images: RGB ``uint8`` (H, W, 3) in R, G, B order; depth ``float`` (H, W) planar metres aligned
pixel-for-pixel with the RGB image (NaN/inf/≤ 0: no return). Masks: ``bool`` (H, W).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np


def check_images(rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate the segmenter inputs (one-line ``ValueError``) and return them as arrays."""
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"segmenter: rgb is {rgb.dtype} {rgb.shape}, expected uint8 (H, W, 3)")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"segmenter: depth shape {depth.shape} ≠ rgb shape {rgb.shape[:2]} (align depth to RGB first)")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"segmenter: depth is {depth.dtype}, expected float metres")
    return rgb, depth


class BallSegmenter(ABC):
    """(rgb uint8 (H, W, 3), depth float (H, W) m) → bool (H, W) mask of the ball; all False when no
    ball is seen. Implementations keep per-stream state (a tracker) if they need it; ``reset()``
    drops it."""

    @abstractmethod
    def segment(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """The ball mask of this frame."""

    def reset(self) -> None:  # noqa: B027 -- optional hook: no-op for segmenters without state
        """Forget any tracking state (a new stream, a new throw)."""

    def __call__(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        return self.segment(rgb, depth)


@dataclass(frozen=True)
class HSVRange:
    """One inclusive box in OpenCV's HSV space: H ∈ [0, 179] (degrees / 2), S, V ∈ [0, 255]."""

    lower: tuple[int, int, int]
    upper: tuple[int, int, int]


@dataclass(frozen=True)
class BallColor:
    """A named ball colour: the union of its HSV boxes (red wraps around H = 0 and needs two)."""

    name: str
    ranges: tuple[HSVRange, ...]


COLOR_PRESETS: dict[str, BallColor] = {
    "orange": BallColor("orange", (HSVRange((5, 120, 90), (22, 255, 255)),)),
    "green": BallColor("green", (HSVRange((40, 90, 50), (85, 255, 255)),)),
    "red": BallColor("red", (HSVRange((0, 130, 80), (4, 255, 255)), HSVRange((170, 130, 80), (179, 255, 255)))),
    "blue": BallColor("blue", (HSVRange((95, 120, 50), (125, 255, 255)),)),
    "yellow": BallColor("yellow", (HSVRange((23, 120, 100), (35, 255, 255)),)),
}
"""Starting points for foam dodgeballs under indoor light; tune them on the real balls (an HSV
picker on a few frames) — saturation floors keep skin, wood and grey floors out."""


def _color(c: str | BallColor) -> BallColor:
    if isinstance(c, BallColor):
        return c
    if c not in COLOR_PRESETS:
        raise ValueError(f"ColorSegmenter: unknown colour {c!r}, presets are {sorted(COLOR_PRESETS)}")
    return COLOR_PRESETS[c]


class ColorSegmenter(BallSegmenter):
    """Weights-free ball segmenter: HSV thresholds for any of ``colors`` (one policy, balls of
    several colours), morphological open then close, the largest connected blob, then the
    blob's pixels whose depth lies within ``depth_tolerance`` of the blob's median depth.

    Pixels without a valid depth return are dropped from the mask (the node could not use them).
    """

    def __init__(self, colors: Sequence[str | BallColor] = ("orange",), open_px: int = 3, close_px: int = 5,
                 min_area_px: int = 12, depth_tolerance: float = 0.15):
        """
        colors: preset names (``COLOR_PRESETS``) or ``BallColor``s; a pixel matching any is a candidate.
        open_px: elliptical opening kernel, px (removes speckle smaller than this; 0 disables).
        close_px: elliptical closing kernel, px (fills specular highlights and seams; 0 disables).
        min_area_px: the largest blob must have at least this many pixels, else no ball.
        depth_tolerance: keep blob pixels within this of the blob's median depth, m (a ball of radius
            ≤ 0.125 m spans ≤ 0.125 m of depth; larger gaps are background seen past its edge).
        """
        self.colors = tuple(_color(c) for c in colors)
        if not self.colors:
            raise ValueError("ColorSegmenter: at least one colour is needed")
        self.min_area_px = int(min_area_px)
        self.depth_tolerance = float(depth_tolerance)
        self._open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px, open_px)) if open_px > 0 else None
        self._close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px)) if close_px > 0 else None

    def color_mask(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 (H, W) 255 where a pixel lies in any HSV box of any colour (before cleanup)."""
        hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
        out = np.zeros(rgb.shape[:2], dtype=np.uint8)
        for color in self.colors:
            for r in color.ranges:
                out |= cv2.inRange(hsv, np.array(r.lower, np.uint8), np.array(r.upper, np.uint8))
        return out

    def segment(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        rgb, depth = check_images(rgb, depth)
        raw = self.color_mask(rgb)
        if self._open is not None:
            raw = cv2.morphologyEx(raw, cv2.MORPH_OPEN, self._open)
        if self._close is not None:
            raw = cv2.morphologyEx(raw, cv2.MORPH_CLOSE, self._close)
        empty = np.zeros(depth.shape, dtype=bool)
        # the blob search runs inside the box around every candidate pixel: the same blobs as on the
        # whole image, at a fraction of its cost on a camera's full resolution (848 × 480: 3-8 ms → < 1)
        x, y, w, h = cv2.boundingRect(raw)
        if w == 0 or h == 0:
            return empty
        raw, depth_box = raw[y : y + h, x : x + w], depth[y : y + h, x : x + w]
        count, labels, stats, _ = cv2.connectedComponentsWithStats(raw, connectivity=8)
        if count <= 1:
            return empty
        areas = stats[1:, cv2.CC_STAT_AREA]
        best = 1 + int(np.argmax(areas))
        if areas[best - 1] < self.min_area_px:
            return empty
        blob = labels == best
        valid = np.isfinite(depth_box) & (depth_box > 0.0)
        blob &= valid
        if not blob.any():
            return empty
        median = float(np.median(depth_box[blob]))
        blob &= np.abs(np.where(valid, depth_box, median) - median) <= self.depth_tolerance
        empty[y : y + h, x : x + w] = blob
        return empty


class LearnedTrackerAdapter(BallSegmenter):
    """The adapter point for a user-installed learned tracker (e.g. EfficientTAM, SAM 2, a YOLO-seg).

    Wrap any callable ``track(rgb, depth) -> mask`` and pass the adapter wherever a
    ``BallSegmenter`` is expected. The callable receives the validated uint8 RGB (H, W, 3) and float
    depth (H, W) in metres, and returns one of:

    - a bool (H, W) mask (True = ball);
    - an integer or float (H, W) array / torch tensor (logits are not accepted: pass probabilities or
      0/1 / 0/255 values), binarised as ``value > threshold`` (uint8 255-masks: ``> threshold·255``);
    - ``None`` when the track is lost — the adapter returns an all-False mask, which the perception
      node turns into an all-far frame.

    Anything else (another shape, a (1, H, W) batch, a string) raises one ``ValueError`` line.

    Plugging in EfficientTAM (or any promptable video tracker), sketched::

        predictor = build_efficienttam_camera_predictor(cfg, ckpt)   # the user's install, user's weights
        seeds = ColorSegmenter(("orange",))                          # cheap detector to prompt the tracker

        class Track:
            started = False
            def __call__(self, rgb, depth):
                if not self.started:
                    seed = seeds(rgb, depth)
                    if not seed.any():
                        return None
                    predictor.load_first_frame(rgb); predictor.add_new_mask(0, 1, seed)
                    self.started = True
                    return seed
                _, logits = predictor.track(rgb)
                return (logits[0, 0] > 0).cpu().numpy()   # bool (H, W)
            def reset(self):
                self.started = False

        segmenter = LearnedTrackerAdapter(Track())

    A ``reset()`` method on the callable, if present, is called by ``LearnedTrackerAdapter.reset``.
    This project ships no learned weights and imports no tracker library.
    """

    def __init__(self, track: Callable[[np.ndarray, np.ndarray], object], threshold: float = 0.5, name: str = ""):
        if not callable(track):
            raise ValueError(f"LearnedTrackerAdapter: {type(track).__name__} is not callable")
        self.track = track
        self.threshold = float(threshold)
        self.name = name or type(track).__name__

    def reset(self) -> None:
        reset = getattr(self.track, "reset", None)
        if callable(reset):
            reset()

    def segment(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        rgb, depth = check_images(rgb, depth)
        out = self.track(rgb, depth)
        if out is None:
            return np.zeros(depth.shape, dtype=bool)
        if hasattr(out, "detach"):  # torch tensor
            out = out.detach().cpu().numpy()
        out = np.asarray(out)
        if out.shape != depth.shape:
            raise ValueError(f"tracker {self.name}: mask shape {out.shape}, expected {depth.shape}")
        if out.dtype == np.bool_:
            return out
        if out.dtype == np.uint8:
            return out > (self.threshold * 255.0 if out.max(initial=0) > 1 else self.threshold)
        if np.issubdtype(out.dtype, np.integer) or np.issubdtype(out.dtype, np.floating):
            return np.nan_to_num(out.astype(np.float64), nan=0.0) > self.threshold
        raise ValueError(f"tracker {self.name}: mask dtype {out.dtype}, expected bool, integer or float")
