"""The deploy-side actor observation: one flat vector per control step, laid out per ``policy.json``.

Owns the proprioceptive history (term-major, oldest → newest, ``meta["history"]`` frames) and the
ring buffer of normalised depth frames read at ``meta["frame_offsets"]`` (control steps ago,
newest first), exactly as training's ``DodgeEnv`` builds its ``actor`` group. It reads only the
policy metadata — never the training environment, the simulator or torch state — so it runs on the
robot's computer beside a TorchScript policy.

Slot names (from ``contract``): every layout entry is a history term except the perception part,
``depth`` (camera policies: ``len(frame_offsets)`` frames of 144 values, row-major 9 × 16) or the
oracle's ``ball_pos_h`` / ``ball_vel_h`` (state policies: one frame each).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pacman_rl.contract import DEPTH_SLOT, FRAME_H, FRAME_SIZE, FRAME_W, ORACLE_TERMS

ORACLE_SLOTS = tuple(name for name, _ in ORACLE_TERMS)


def _as_array(value, name: str) -> np.ndarray:
    """A float64 NumPy copy of a NumPy array / torch tensor / sequence."""
    if hasattr(value, "detach"):  # torch.Tensor, without importing torch here
        value = value.detach().cpu().numpy()
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"observation term {name!r}: not numeric ({type(value).__name__})") from None


class ObservationBuilder:
    """Builds the policy's flat actor vector from per-step terms and depth frames.

    ``reset(terms, depth_frame)`` fills every history slot and every depth slot with the given frame
    (training's reset); ``push(terms, depth_frame)`` advances one control step. Both return the
    (obs_dim,) float32 vector. ``terms`` maps each history term (``base_ang_vel`` 3,
    ``projected_gravity`` 3, ``command`` 3, ``joint_pos`` = q − q_default 29, ``joint_vel`` 29,
    ``last_action`` 29, and ``gimbal_angle`` 1 for a gimbal policy) — plus ``ball_pos_h`` /
    ``ball_vel_h`` for a state policy — to a (dim,) array or tensor. ``depth_frame`` is the
    normalised (9, 16) or (144,) frame for a camera policy and is ignored (may be None) otherwise.
    Missing, unknown, wrong-shaped or non-finite inputs raise ``ValueError`` with one line.
    """

    def __init__(self, meta: Mapping):
        try:
            layout = {name: (int(s["start"]), int(s["frames"]), int(s["dim"])) for name, s in meta["layout"].items()}
            obs_dim, history = int(meta["obs_dim"]), int(meta["history"])
        except (KeyError, TypeError) as err:
            raise ValueError(f"policy metadata: missing or malformed field {err} (layout/obs_dim/history)") from None
        self.obs_dim = obs_dim
        self.history = history
        self.layout = dict(sorted(layout.items(), key=lambda kv: kv[1][0]))
        self._check_tiling()

        self.history_terms = {n: d for n, (_, f, d) in self.layout.items() if n != DEPTH_SLOT and n not in ORACLE_SLOTS}
        """Name → dim of each term kept in the proprioceptive history, in layout order."""
        self.oracle_terms = {n: self.layout[n][2] for n in ORACLE_SLOTS if n in self.layout}
        for name, _ in self.history_terms.items():
            frames = self.layout[name][1]
            if frames != history:
                raise ValueError(f"policy metadata: term {name!r} has {frames} frames but history is {history}")
        for name in self.oracle_terms:
            if self.layout[name][1] != 1:
                raise ValueError(f"policy metadata: oracle term {name!r} has {self.layout[name][1]} frames, expected 1")

        self.uses_depth = DEPTH_SLOT in self.layout
        self.frame_offsets: tuple[int, ...] = ()
        if self.uses_depth:
            offsets = tuple(int(o) for o in meta.get("frame_offsets", ()))
            _, frames, dim = self.layout[DEPTH_SLOT]
            if len(offsets) != frames or dim != FRAME_SIZE:
                raise ValueError(f"policy metadata: depth slot is {frames} × {dim} but frame_offsets "
                                 f"{list(offsets)} × {FRAME_SIZE} expected")
            if min(offsets) < 0:
                raise ValueError(f"policy metadata: negative frame offset in {list(offsets)}")
            self.frame_offsets = offsets
        self._ring_len = max(self.frame_offsets) + 1 if self.uses_depth else 1
        self._ring = np.ones((self._ring_len, FRAME_SIZE), dtype=np.float32)  # newest at _head
        self._head = 0
        self._hist = {n: np.zeros((history, d), dtype=np.float32) for n, d in self.history_terms.items()}
        self._started = False

    # ------------------------------------------------------------------ validation

    def _check_tiling(self) -> None:
        """The slots must tile [0, obs_dim) exactly: no gap, no overlap, no size mismatch."""
        implied, cursor = 0, 0
        for name, (start, frames, dim) in self.layout.items():
            if start != cursor:
                raise ValueError(f"policy metadata: slot {name!r} starts at {start}, expected {cursor} "
                                 "(gap or overlap)")
            cursor = start + frames * dim
            implied = cursor
        if implied != self.obs_dim:
            raise ValueError(f"policy metadata: obs_dim is {self.obs_dim} but the layout implies {implied}")

    def _term(self, terms: Mapping, name: str, dim: int) -> np.ndarray:
        value = _as_array(terms[name], name)
        if value.shape != (dim,):
            raise ValueError(f"observation term {name!r}: shape {tuple(value.shape)}, expected ({dim},)")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"observation term {name!r}: non-finite value {value[~np.isfinite(value)][0]}")
        return value.astype(np.float32)

    def _frame(self, terms: Mapping) -> dict[str, np.ndarray]:
        expected = set(self.history_terms) | set(self.oracle_terms)
        given = set(terms)
        if given != expected:
            missing, extra = sorted(expected - given), sorted(given - expected)
            raise ValueError(f"observation terms: missing {missing}, unexpected {extra} "
                             f"(policy expects {sorted(expected)})")
        return {n: self._term(terms, n, d) for n, d in {**self.history_terms, **self.oracle_terms}.items()}

    def _depth(self, depth_frame) -> np.ndarray | None:
        if not self.uses_depth:
            return None
        if depth_frame is None:
            raise ValueError("depth frame: None, but this policy reads a (9, 16) normalised depth frame")
        frame = _as_array(depth_frame, "depth")
        if frame.shape not in ((FRAME_H, FRAME_W), (FRAME_SIZE,)):
            raise ValueError(f"depth frame: shape {tuple(frame.shape)}, expected ({FRAME_H}, {FRAME_W}) or "
                             f"({FRAME_SIZE},)")
        if not np.all(np.isfinite(frame)):
            raise ValueError("depth frame: non-finite value (the perception node outputs far = 1.0, never NaN)")
        return frame.reshape(-1).astype(np.float32)

    # ------------------------------------------------------------------ stepping

    def reset(self, terms: Mapping, depth_frame=None) -> np.ndarray:
        """Fill the whole history and depth ring with this frame; the (obs_dim,) vector."""
        frame, depth = self._frame(terms), self._depth(depth_frame)
        for name in self.history_terms:
            self._hist[name][:] = frame[name]
        if depth is not None:
            self._ring[:] = depth
        self._head = 0
        self._started = True
        return self._assemble(frame)

    def push(self, terms: Mapping, depth_frame=None) -> np.ndarray:
        """Advance one control step (the first call after construction acts as ``reset``)."""
        if not self._started:
            return self.reset(terms, depth_frame)
        frame, depth = self._frame(terms), self._depth(depth_frame)
        for name in self.history_terms:
            hist = self._hist[name]
            hist[:-1] = hist[1:]
            hist[-1] = frame[name]
        if depth is not None:
            self._head = (self._head + 1) % self._ring_len
            self._ring[self._head] = depth
        return self._assemble(frame)

    def _assemble(self, frame: dict[str, np.ndarray]) -> np.ndarray:
        obs = np.empty(self.obs_dim, dtype=np.float32)
        for name, (start, frames, dim) in self.layout.items():
            stop = start + frames * dim
            if name in self.history_terms:
                obs[start:stop] = self._hist[name].reshape(-1)  # oldest → newest
            elif name in self.oracle_terms:
                obs[start:stop] = frame[name]
            else:  # depth, newest first
                slots = [(self._head - o) % self._ring_len for o in self.frame_offsets]
                obs[start:stop] = self._ring[slots].reshape(-1)
        return obs
