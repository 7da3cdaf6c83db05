"""Perception: what the actor sees of the ball — the state oracle, or the masked 16 × 9 depth camera.

Owns the MuJoCo-Warp render context of the head camera, the ball mask (segmentation decides which
pixels are ball; everything else reads the far plane), low-percentile pooling of supersampled
frames, the sim-to-real randomisations, normalisation, the per-world frame ring buffer and the
gimbal's servo target: the oracle's aim at the true ball, or the tracker's at the ball-state
estimate of the gimbal camera's own depth (``env.gimbal_aim``; the rule is
``contract.GimbalTracker``, the estimate the env's ``BallSource``'s). It reads simulator state and
writes only the gimbal's servo target; it knows nothing of rewards or policies. The pure functions
(``pool_low_percentile``, ``randomize_depth``, ``normalize_depth``) are shared with the deploy-side
perception node so both build the same frame.
"""

from __future__ import annotations

import math

import mujoco
import mujoco_warp as mjw
import torch
import torch.nn.functional as F
import warp as wp

from pacman_rl.config import EnvCfg, PerceptionCfg, SimCfg
from pacman_rl.contract import (
    FRAME_H,
    FRAME_SIZE,
    FRAME_W,
    GimbalTracker,
    gimbal_target,
    normalize_depth,
    pool_low_percentile,
)
from pacman_rl.robot import g1
from pacman_rl.rotations import quat_mul
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import BALL_GROUP, CAMERA_MOUNT_POS, HEAD_CAMERA, OCCLUDER_GROUPS


@wp.kernel
def _mask_ball_depth(
    depth_data: wp.array2d(dtype=float),
    seg_data: wp.array2d(dtype=wp.vec2i),
    offset: int,
    swap_depth: wp.array2d(dtype=float),
    swap_seg: wp.array2d(dtype=wp.vec2i),
    swap_offset: int,
    swap: wp.array(dtype=wp.int32),
    ball_geom: int,
    far: float,
    out: wp.array2d(dtype=float),
):
    """Keep the planar depth of rays whose first hit is the ball geom; the far plane elsewhere. A
    world with ``swap`` set reads the render traced against the other occluders."""
    w, p = wp.tid()
    s = seg_data[w, offset + p]
    d = depth_data[w, offset + p]
    if swap[w] != 0:
        s = swap_seg[w, swap_offset + p]
        d = swap_depth[w, swap_offset + p]
    if s[0] == ball_geom and s[1] == int(mujoco.mjtObj.mjOBJ_GEOM.value) and d > 0.0:
        out[w, p] = d
    else:
        out[w, p] = far


def randomize_depth(depth: torch.Tensor, far: float, cfg: PerceptionCfg, gen: torch.Generator) -> torch.Tensor:
    """Sim-to-real corruption of (N, 9, 16) masked depth in metres; each knob touches only its part.

    - edge flicker: pixels bordering the ball take the nearest neighbouring ball depth;
    - depth offset and jitter: one uniform offset per frame plus Gaussian noise per pixel, on ball
      pixels;
    - pixel dropout: ball pixels read empty;
    - whole-ball dropout: the entire frame reads empty.
    """
    ball = depth < far
    out = depth
    if cfg.edge_flicker > 0:
        near_ball = F.max_pool2d(ball.float().unsqueeze(1), 3, stride=1, padding=1).squeeze(1) > 0
        border = near_ball & ~ball
        ball_depth = torch.where(ball, depth, torch.full_like(depth, float("inf")))
        neighbour = -F.max_pool2d(-ball_depth.unsqueeze(1), 3, stride=1, padding=1).squeeze(1)
        flip = border & (torch.rand(depth.shape, generator=gen, device=depth.device) < cfg.edge_flicker)
        out = torch.where(flip, neighbour, out)
    if cfg.depth_jitter > 0 or cfg.depth_offset > 0:
        n = depth.shape[0]
        offset = cfg.depth_offset * (2 * torch.rand(n, 1, 1, generator=gen, device=depth.device) - 1)
        noise = offset + cfg.depth_jitter * torch.randn(depth.shape, generator=gen, device=depth.device)
        out = torch.where(ball, (out + noise).clamp(max=far - 1e-4), out)
    if cfg.pixel_dropout > 0:
        drop = ball & (torch.rand(depth.shape, generator=gen, device=depth.device) < cfg.pixel_dropout)
        out = torch.where(drop, torch.full_like(out, far), out)
    if cfg.ball_dropout > 0:
        gone = torch.rand(depth.shape[0], generator=gen, device=depth.device) < cfg.ball_dropout
        out = torch.where(gone.view(-1, 1, 1), torch.full_like(out, far), out)
    return out


def camera_randomized(cfg: EnvCfg) -> bool:
    """The env's camera gets a pose and field of view of its own in each world and episode
    (``env.camera``'s mount and fovy noise, with its randomisation on, for a camera policy)."""
    c = cfg.camera
    return (cfg.perception in ("fixed_camera", "gimbal") and c.randomize
            and (c.mount_position_noise > 0 or c.mount_angle_noise > 0 or c.fovy_noise > 0))


def _axis_quat(angle: torch.Tensor, axis: int) -> torch.Tensor:
    """(N,) angles, rad → (N, 4) w x y z quaternions of the rotations about x, y or z (``axis``)."""
    q = torch.zeros(angle.shape[0], 4, device=angle.device, dtype=angle.dtype)
    q[:, 0] = torch.cos(angle / 2)
    q[:, 1 + axis] = torch.sin(angle / 2)
    return q


class Clutter:
    """False segments in the masked depth of N worlds (SPEC §5; training randomisation): in
    ``clutter_fraction`` of the worlds up to ``clutter_blobs`` rectangles, each present with
    ``clutter_chance``, centred uniformly over the frame, half-sizes of ``clutter_half_size`` of
    its height and width, at a depth of ``clutter_depth``. Drawn per episode (``reset``), they
    wobble every control step (``step``) as a world-fixed object does when the robot moves: a
    lateral random walk in metres at the blob's depth, mapped to pixels through that depth and the
    field of view, and a depth random walk, each bounded (``clutter_*_walk``, ``clutter_*_bound``).
    ``frame`` is the (N, 9, 16) clutter depth, metres (the far plane where none)."""

    def __init__(self, n: int, cfg: PerceptionCfg, fovy: float, gen: torch.Generator, device):
        b = cfg.clutter_blobs
        self.cfg, self.gen, self.device = cfg, gen, device
        self.focal = 0.5 * FRAME_H / math.tan(math.radians(fovy) / 2)  # pixels, both axes
        self.present = torch.zeros(n, b, dtype=torch.bool, device=device)
        self.centre = torch.zeros(n, b, 2, device=device)
        """(N, B, 2) where each blob appeared: (column, row), continuous pixels."""
        self.half = torch.zeros(n, b, 2, device=device)
        """(N, B, 2) half-width and half-height, pixels."""
        self.depth = torch.zeros(n, b, device=device)
        """(N, B) the depth each blob appeared at, m."""
        self.shift = torch.zeros(n, b, 2, device=device)
        """(N, B, 2) its lateral walk so far (right, up), m at its depth."""
        self.dz = torch.zeros(n, b, device=device)
        """(N, B) its depth walk so far, m."""
        self._xs = torch.arange(FRAME_W, device=device).view(1, 1, 1, -1) + 0.5
        self._ys = torch.arange(FRAME_H, device=device).view(1, 1, -1, 1) + 0.5

    def reset(self, mask: torch.Tensor) -> None:
        """New blobs for the worlds of ``mask`` (N,) bool."""
        c, (n, b) = self.cfg, self.present.shape
        u = torch.rand(n, b, 7, generator=self.gen, device=self.device)
        world = torch.rand(n, 1, generator=self.gen, device=self.device) < c.clutter_fraction
        present = world & (u[..., 0] < c.clutter_chance)
        size = torch.tensor([FRAME_W, FRAME_H], device=self.device, dtype=torch.float32)
        lo, hi = c.clutter_half_size
        d0, d1 = c.clutter_depth
        m, m2 = mask.view(-1, 1), mask.view(-1, 1, 1)
        self.present.copy_(torch.where(m, present, self.present))
        self.centre.copy_(torch.where(m2, u[..., 1:3] * size, self.centre))
        self.half.copy_(torch.where(m2, (lo + (hi - lo) * u[..., 3:5]) * size, self.half))
        self.depth.copy_(torch.where(m, d0 + (d1 - d0) * u[..., 5], self.depth))
        self.shift.masked_fill_(m2, 0.0)
        self.dz.masked_fill_(m, 0.0)

    def step(self) -> None:
        """One control step of every blob's wobble."""
        c = self.cfg
        noise = torch.randn(*self.shift.shape[:2], 3, generator=self.gen, device=self.device)
        self.shift.copy_((self.shift + c.clutter_lateral_walk * noise[..., :2]).clamp(-c.clutter_lateral_bound,
                                                                                       c.clutter_lateral_bound))
        self.dz.copy_((self.dz + c.clutter_depth_walk * noise[..., 2]).clamp(-c.clutter_depth_bound,
                                                                             c.clutter_depth_bound))

    def now(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each blob's (centre (N, B, 2) pixels, half-size (N, B, 2) pixels, depth (N, B) m) now."""
        depth = (self.depth + self.dz).clamp(self.cfg.near + 1e-3, self.cfg.far - 1e-3)
        shift_px = self.shift * (self.focal / depth).unsqueeze(-1)
        centre = self.centre + torch.stack([shift_px[..., 0], -shift_px[..., 1]], dim=-1)  # image rows go down
        return centre, self.half, depth

    def frame(self) -> torch.Tensor:
        """(N, 9, 16) the nearest blob's depth at each pixel centre it covers, m; far elsewhere."""
        centre, half, depth = self.now()
        col = lambda t: t.unsqueeze(-1).unsqueeze(-1)  # noqa: E731  (N, B) → (N, B, 1, 1)
        inside = (((self._xs - col(centre[..., 0])).abs() <= col(half[..., 0]))
                  & ((self._ys - col(centre[..., 1])).abs() <= col(half[..., 1])) & col(self.present))
        blob = torch.where(inside, col(depth), torch.full_like(inside, self.cfg.far, dtype=depth.dtype))
        return blob.amin(dim=1) if blob.shape[1] else torch.full((depth.shape[0], FRAME_H, FRAME_W), self.cfg.far,
                                                                 device=self.device)


class FrameStack:
    """Per-world ring buffer of normalised frames; ``stacked()`` gives the frames at ``offsets``
    control steps ago, newest first. All worlds advance together; the write slot lives on the
    device and every update is in place, so a step can be captured as a CUDA graph."""

    def __init__(self, num_worlds: int, offsets: tuple[int, ...], frame_size: int, device):
        self.offsets = torch.tensor(offsets, device=device)
        self.length = max(offsets) + 1
        self.buffer = torch.ones(num_worlds, self.length, frame_size, device=device)  # (N, L, 144)
        self.head = torch.zeros(1, dtype=torch.long, device=device)

    def push(self, frame: torch.Tensor, reset: torch.Tensor, advance: bool = True) -> None:
        """Append ``frame`` (N, 144); worlds in ``reset`` get every slot filled with it.
        ``advance=False`` only refills the ``reset`` worlds."""
        if advance:
            self.head.copy_((self.head + 1) % self.length)
            self.buffer.index_copy_(1, self.head, frame.unsqueeze(1))
        self.buffer.copy_(torch.where(reset.view(-1, 1, 1), frame.unsqueeze(1).expand_as(self.buffer), self.buffer))

    def stacked(self) -> torch.Tensor:
        """(N, len(offsets) · 144), newest first."""
        slots = (self.head - self.offsets) % self.length
        return self.buffer.index_select(1, slots).reshape(self.buffer.shape[0], -1)


class DepthCamera:
    """The head camera of every world, rendered by MuJoCo-Warp's ray tracer as masked depth.

    Only the ball's group and one of the robot's groups (``cfg.occluders``: its collision capsules
    or its visual meshes) are traced: the robot's own limbs occlude the ball, and segmentation (not
    depth alone) decides which pixels are ball. With ``cfg.occluder_swap_fraction`` (and
    ``randomize``) a second render context traces the other group, and ``draw_occluders`` picks,
    per world and episode, which one the world's frame comes from.
    """

    def __init__(self, sim: BatchedSim, cfg: PerceptionCfg, graph_key: str = "render"):
        self.sim = sim
        self.cfg = cfg
        self.graph_key = graph_key
        """The name of this camera's captured launch sequence (one per render context)."""
        k = cfg.supersample
        self.width, self.height = FRAME_W * k, FRAME_H * k
        self.swaps = cfg.randomize and cfg.occluder_swap_fraction > 0
        """Some worlds trace the other occluders (a second render context)."""
        with wp.ScopedDevice(sim.wp_device):
            self.rc = self._context(cfg.occluders)
            other = next(o for o in OCCLUDER_GROUPS if o != cfg.occluders)
            self.rc_swap = self._context(other) if self.swaps else self.rc
            self._offset = int(self.rc.depth_adr.numpy()[0])
            self._swap_offset = int(self.rc_swap.depth_adr.numpy()[0])
            self._swap = wp.zeros(sim.num_worlds, dtype=wp.int32)
            self._masked = wp.zeros((sim.num_worlds, self.width * self.height), dtype=float)
        self.swapped = wp.to_torch(self._swap)
        """(N,) int32, 1 where the world's frame traces the other occluders this episode."""
        self.masked = wp.to_torch(self._masked)  # (N, H·W) metres, far where no ball

    def _context(self, occluders: str):
        sim = self.sim
        return mjw.create_render_context(
            sim.mj_model, nworld=sim.num_worlds, cam_res=(self.width, self.height), render_rgb=False,
            render_depth=True, render_seg=True, enabled_geom_groups=[BALL_GROUP, OCCLUDER_GROUPS[occluders]],
            cam_active=[HEAD_CAMERA], use_textures=False, use_shadows=False,
            use_precomputed_rays=not sim.camera_per_world)  # per-world fields of view: rays per world

    def draw_occluders(self, mask: torch.Tensor, gen: torch.Generator) -> None:
        """The worlds of ``mask`` (N,) draw which occluders they trace this episode (with
        ``swaps``; a no-op otherwise, drawing nothing from ``gen``)."""
        if not self.swaps:
            return
        u = torch.rand(self.sim.num_worlds, generator=gen, device=self.sim.torch_device)
        draw = (u < self.cfg.occluder_swap_fraction).to(torch.int32)
        self.swapped.copy_(torch.where(mask, draw, self.swapped))

    def _render(self) -> None:
        sim = self.sim
        for rc in (self.rc, self.rc_swap) if self.swaps else (self.rc,):
            mjw.refit_bvh(sim.model, sim.data, rc)
            mjw.render(sim.model, sim.data, rc)
        wp.launch(_mask_ball_depth, dim=(sim.num_worlds, self.width * self.height),
                  inputs=[self.rc.depth_data, self.rc.seg_data, self._offset, self.rc_swap.depth_data,
                          self.rc_swap.seg_data, self._swap_offset, self._swap, sim.index.ball_geom,
                          self.cfg.far, self._masked])

    def render_full(self) -> torch.Tensor:
        """(N, 9k, 16k) masked planar depth in metres of the current state, one ray per pixel (a
        view of the render buffer, overwritten by the next render)."""
        self.sim.run_graph(self.graph_key, self._render)
        return self.masked.view(-1, self.height, self.width)

    def render(self) -> torch.Tensor:
        """(N, 9, 16) masked depth in metres of the current state (pooled when supersampled)."""
        return pool_low_percentile(self.render_full(), self.cfg.supersample, self.cfg.pool_percentile)


class Perception:
    """The perception part of the actor observation for ``env.perception`` ∈ {state, fixed_camera,
    gimbal, none} (none: proprioception only, for the walk policy)."""

    def __init__(self, cfg: EnvCfg, sim_cfg: SimCfg, sim: BatchedSim, gen: torch.Generator):
        self.mode = cfg.perception
        self.cfg = cfg.camera
        self.sim_cfg = sim_cfg
        self.sim = sim
        self.gen = gen
        self.randomize = cfg.camera.randomize
        self.uses_camera = self.mode in ("fixed_camera", "gimbal")
        n = sim.num_worlds
        self.visible = torch.zeros(n, dtype=torch.bool, device=sim.torch_device)
        """(N,) ball pixels in the current clean frame (camera modes) / ball in flight (state)."""
        if self.uses_camera:
            self.camera = DepthCamera(sim, cfg.camera)
            self.stack = FrameStack(n, cfg.camera.frame_offsets, FRAME_SIZE, sim.torch_device)
            self.frame_m = torch.full((n, FRAME_H, FRAME_W), cfg.camera.far, device=sim.torch_device)
            """(N, 9, 16) the latest clean masked depth, metres."""
            self.clutter = Clutter(n, cfg.camera, sim_cfg.camera_fovy, gen, sim.torch_device)
            """The false segments of the training randomisation (``env.camera.clutter_*``)."""
        self.camera_randomized = camera_randomized(cfg)
        """Each world's camera pose on its mount and field of view are drawn per episode."""
        if self.camera_randomized:
            cam = sim.index.camera
            self._cam = cam
            self._cam_pos0 = sim.cam_pos[0, cam].clone()
            self._cam_quat0 = sim.cam_quat[0, cam].clone()
            self._cam_fovy0 = float(sim.cam_fovy[0, cam])
        if self.mode == "gimbal":
            if sim.index.gimbal_qpos is None:
                raise ValueError("perception=gimbal needs the scene built with gimbal=True")
            self._torso = mujoco.mj_name2id(sim.mj_model, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY)
            self._gimbal_ctrl = sim.mj_model.nu - 1
            self._mount_t = torch.tensor(CAMERA_MOUNT_POS, device=sim.torch_device)
        self.aim_mode = cfg.gimbal_aim
        """What points the gimbal (gimbal mode): ``oracle`` or ``tracker``."""
        self.tracker: GimbalTracker | None = None
        """The tracker's aim (``env.gimbal_aim=tracker``)."""
        if self.mode == "gimbal" and self.aim_mode == "tracker":
            self.tracker = GimbalTracker(n, sim.control_dt, sim_cfg, cfg.tracker, sim.torch_device,
                                         floor_height=cfg.estimator.floor_height)

    def perturb_camera(self, mask: torch.Tensor) -> None:
        """A new camera in the worlds of ``mask`` (N,) (an episode's start; ``camera_randomized``):
        its position on the mount within ± ``mount_position_noise`` per axis, its orientation turned
        about the mount's x, y and z by up to ± ``mount_angle_noise``, its field of view within
        ± ``fovy_noise`` of the trained one; and which occluders the world traces
        (``occluder_swap_fraction``). Write before the kinematics that place the camera."""
        if self.uses_camera:
            self.camera.draw_occluders(mask, self.gen)
        if not self.camera_randomized:
            return
        c, sim, n = self.cfg, self.sim, self.sim.num_worlds
        u = 2 * torch.rand(n, 7, generator=self.gen, device=sim.torch_device) - 1
        pos = self._cam_pos0 + c.mount_position_noise * u[:, :3]
        angle = math.radians(c.mount_angle_noise) * u[:, 3:6]
        turn = quat_mul(_axis_quat(angle[:, 2], 2), quat_mul(_axis_quat(angle[:, 1], 1), _axis_quat(angle[:, 0], 0)))
        quat = quat_mul(turn, self._cam_quat0.expand(n, 4))  # turned in the mount's frame
        fovy = self._cam_fovy0 * (1 + c.fovy_noise * u[:, 6])
        m = mask.unsqueeze(-1)
        sim.cam_pos[:, self._cam] = torch.where(m, pos, sim.cam_pos[:, self._cam])
        sim.cam_quat[:, self._cam] = torch.where(m, quat, sim.cam_quat[:, self._cam])
        sim.cam_fovy[:, self._cam] = torch.where(mask, fovy, sim.cam_fovy[:, self._cam])

    @property
    def dim(self) -> int:
        """Size of the perception part of the actor vector."""
        if self.mode == "none":
            return 0
        return len(self.cfg.frame_offsets) * FRAME_SIZE if self.uses_camera else 6

    def gimbal_angle(self) -> torch.Tensor:
        """(N, 1) gimbal pitch, rad (gimbal mode)."""
        return self.sim.qpos[:, self.sim.index.gimbal_qpos].unsqueeze(-1)

    def aim(self, ball_pos_w: torch.Tensor, active: torch.Tensor, ctrl: torch.Tensor, estimate=None) -> None:
        """Gimbal mode: write the aim into the gimbal's servo target column of ``ctrl``: the
        oracle's at the true ball ``ball_pos_w`` (N, 3) while ``active`` (N,), or the tracker's at
        ``estimate`` (an ``estimator.BallEstimate`` of the gimbal camera's own depth)."""
        if self.mode != "gimbal":
            return
        sim = self.sim
        torso_pos, torso_quat = sim.xpos[:, self._torso], sim.xquat[:, self._torso]
        if self.tracker is not None:
            pitch = self.tracker.command(torso_pos, torso_quat, estimate.pos_w, estimate.vel_w, estimate.valid)
        else:
            pitch = gimbal_target(torso_pos, torso_quat, ball_pos_w, active, self.sim_cfg, self._mount_t)
        ctrl[:, self._gimbal_ctrl] = pitch

    def update(self, reset: torch.Tensor, in_flight: torch.Tensor, advance: bool = True) -> None:
        """After the step's state is final: render, corrupt (training), normalise, push the frame.
        Worlds in ``reset`` start a new episode: new clutter, every stacked frame this one.
        ``advance=False``: a second pass in the same control step, after an auto-reset, that
        only refreshes the ``reset`` worlds."""
        if self.tracker is not None:
            self.tracker.reset(reset)
        if not self.uses_camera:
            self.visible.copy_(in_flight)
            return
        clean = self.camera.render()
        fresh = reset.view(-1, 1, 1) | advance
        self.frame_m.copy_(torch.where(fresh, clean, self.frame_m))
        self.visible.copy_(torch.where(fresh.view(-1), (clean < self.cfg.far).flatten(1).any(-1), self.visible))
        seen = clean
        if self.randomize:
            seen = randomize_depth(clean, self.cfg.far, self.cfg, self.gen)
            if self.cfg.clutter_fraction > 0 and self.cfg.clutter_blobs > 0:
                if advance:
                    self.clutter.step()
                self.clutter.reset(reset)
                seen = torch.minimum(seen, self.clutter.frame())
        frame = normalize_depth(seen, self.cfg.near, self.cfg.far).reshape(clean.shape[0], -1)
        self.stack.push(frame, reset, advance)

    def observation(self, ball_pos_h: torch.Tensor, ball_vel_h: torch.Tensor) -> torch.Tensor:
        """(N, dim): the oracle's ball state in the heading frame, or the stacked depth frames."""
        if self.uses_camera:
            return self.stack.stacked()
        if self.mode == "none":
            return ball_pos_h[:, :0]
        return torch.cat([ball_pos_h, ball_vel_h], dim=-1)
