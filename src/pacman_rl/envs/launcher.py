"""Ball launcher: throw distributions (frontal, omni), per-world throw timers, seeded replay.

A throw is drawn *relative to the robot* (heading frame, about the base position at launch) so the
same seeded list can be replayed against any policy; ``launch_state`` turns it into a world-frame
ball position and velocity when it is fired. ``Launcher`` owns the per-world timers and flight
bookkeeping and writes the ball's state through ``BatchedSim``; it computes no rewards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from pacman_rl.config import ThrowCfg

GRAVITY = 9.81


@dataclass
class Throws:
    """K throws, each relative to the robot at launch (heading frame, origin at the base's xy)."""

    launch_pos: torch.Tensor
    """(K, 3) launch point: x ahead, y left, z height above the floor, m."""
    aim: torch.Tensor
    """(K, 3) aim point (aim noise included, velocity lead not): x, y in the heading frame, z height."""
    flight_time: torch.Tensor
    """(K,) planned time from launch to the aim point, s."""
    radius: torch.Tensor
    """(K,) ball radius, m."""
    up: torch.Tensor
    """(K,) bool: UP threat (rising to torso/head height) vs DOWN (falling onto the legs)."""

    def __len__(self) -> int:
        return self.flight_time.shape[0]

    def to(self, device) -> Throws:
        return Throws(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def index(self, idx) -> Throws:
        return Throws(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def as_dict(self) -> dict[str, list]:
        """JSON-ready lists (saved with benchmark results)."""
        return {f.name: getattr(self, f.name).cpu().tolist() for f in fields(self)}

    @staticmethod
    def from_dict(data: dict) -> Throws:
        return Throws(**{f.name: torch.tensor(data[f.name], dtype=torch.bool if f.name == "up" else torch.float32)
                         for f in fields(Throws)})


def _uniform(n: int, rng: tuple[float, float], gen: torch.Generator, device) -> torch.Tensor:
    lo, hi = rng
    return lo + (hi - lo) * torch.rand(n, generator=gen, device=device)


def _threat_split(n: int, cfg: ThrowCfg, gen: torch.Generator, device, balanced: bool) -> torch.Tensor:
    if balanced:  # exactly round(n * up_fraction) UP throws, in a seeded random order
        n_up = round(n * cfg.up_fraction)
        up = torch.arange(n, device=device) < n_up
        return up[torch.randperm(n, generator=gen, device=device)]
    return torch.rand(n, generator=gen, device=device) < cfg.up_fraction


def sample_frontal(n: int, cfg: ThrowCfg, gen: torch.Generator, device="cpu", balanced: bool = False) -> Throws:
    """Frontal throws (SPEC §3): 2–3 m ahead within ±25°, 0.58–0.63 s flights, UP/DOWN threats."""
    up = _threat_split(n, cfg, gen, device, balanced)
    d = _uniform(n, cfg.distance, gen, device)
    theta = torch.deg2rad(_uniform(n, cfg.lateral_angle, gen, device))
    z_down = _uniform(n, cfg.down_height, gen, device)
    z_up = _uniform(n, cfg.up_height, gen, device)
    z0 = torch.where(up, z_up, z_down)
    t = _uniform(n, cfg.flight_time, gen, device)
    t_fall = torch.sqrt(2.0 * (z0 - cfg.down_min_height).clamp(min=1e-6) / GRAVITY)
    t = torch.where(up, t, torch.minimum(t, t_fall))
    aim_z_up = _uniform(n, cfg.up_aim_height, gen, device)
    aim_z = torch.where(up, aim_z_up, z0 - 0.5 * GRAVITY * t**2)
    noise = cfg.aim_noise * torch.randn(n, 2, generator=gen, device=device)
    launch = torch.stack([d, d * torch.tan(theta), z0], dim=-1)
    aim = torch.cat([noise, aim_z.unsqueeze(-1)], dim=-1)
    radius = _uniform(n, cfg.radius, gen, device)
    return Throws(launch, aim, t, radius, up)


def omni_flight_time(horizontal: torch.Tensor, dz: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
    """Flight time of the flatter ballistic arc covering ``horizontal`` and ``dz`` at ``speed``.

    From v² t² = D² + (dz + g t²/2)²: a quadratic in u = t², smaller root (lower arc). Where the speed
    cannot reach, the apex-optimal time is returned (discriminant clamped at zero).
    """
    g = GRAVITY
    b = speed**2 - dz * g
    disc = (b**2 - g**2 * (horizontal**2 + dz**2)).clamp(min=0.0)
    u = (b - torch.sqrt(disc)) / (0.5 * g**2)
    return torch.sqrt(u.clamp(min=1e-6))


def sample_omni(n: int, cfg: ThrowCfg, gen: torch.Generator, device="cpu", balanced: bool = False) -> Throws:
    """Omni throws (SPEC §3): any bearing, 8–10 m, 12–15 m/s, aimed at torso or legs."""
    up = _threat_split(n, cfg, gen, device, balanced)
    bearing = 2 * math.pi * torch.rand(n, generator=gen, device=device)
    d = _uniform(n, cfg.omni_distance, gen, device)
    z0 = _uniform(n, cfg.omni_height, gen, device)
    speed = _uniform(n, cfg.omni_speed, gen, device)
    aim_z = torch.where(up, _uniform(n, cfg.up_aim_height, gen, device),
                        _uniform(n, cfg.omni_down_aim_height, gen, device))
    noise = cfg.aim_noise * torch.randn(n, 2, generator=gen, device=device)
    launch = torch.stack([d * torch.cos(bearing), d * torch.sin(bearing), z0], dim=-1)
    horizontal = torch.linalg.norm(launch[:, :2] - noise, dim=-1)
    t = omni_flight_time(horizontal, aim_z - z0, speed)
    aim = torch.cat([noise, aim_z.unsqueeze(-1)], dim=-1)
    radius = _uniform(n, cfg.radius, gen, device)
    return Throws(launch, aim, t, radius, up)


def sample_throws(n: int, cfg: ThrowCfg, gen: torch.Generator, device="cpu", balanced: bool = False) -> Throws:
    """``n`` throws of ``cfg.distribution``; ``balanced`` fixes the UP share exactly (benchmarks)."""
    fn = sample_frontal if cfg.distribution == "frontal" else sample_omni
    return fn(n, cfg, gen, device, balanced)


def seeded_throws(n: int, seed: int, cfg: ThrowCfg | None = None) -> Throws:
    """The benchmark's throw set: ``n`` throws (half UP, half DOWN) from ``seed``, on the CPU."""
    gen = torch.Generator().manual_seed(seed)
    return sample_throws(n, cfg or ThrowCfg(), gen, "cpu", balanced=True)


def yaw_rotate(xy: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Rotate (…, 2) vectors by ``yaw`` (…,) about z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


def launch_state(throws: Throws, base_xy: torch.Tensor, yaw: torch.Tensor, lead_vel_xy: torch.Tensor | None,
                 physics_dt: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World-frame ball launch position and velocity, and the aim point, for robots at ``base_xy``.

    Horizontal velocity covers aim − launch in the flight time; vertical velocity reaches the aim
    height then. The ``+ g·dt/2`` term makes the arc exact at every physics step under MuJoCo's
    semi-implicit Euler (which otherwise lands ``g·dt·t/2`` ≈ 1.5 cm low at 0.6 s).
    Returns (pos_w (K,3), vel_w (K,3), aim_w (K,3)).
    """
    t = throws.flight_time
    p0 = torch.cat([base_xy + yaw_rotate(throws.launch_pos[:, :2], yaw), throws.launch_pos[:, 2:]], dim=-1)
    aim_xy = base_xy + yaw_rotate(throws.aim[:, :2], yaw)
    if lead_vel_xy is not None:
        aim_xy = aim_xy + lead_vel_xy * t.unsqueeze(-1)
    aim = torch.cat([aim_xy, throws.aim[:, 2:]], dim=-1)
    v_xy = (aim_xy - p0[:, :2]) / t.unsqueeze(-1)
    v_z = (aim[:, 2] - p0[:, 2]) / t + 0.5 * GRAVITY * t + 0.5 * GRAVITY * physics_dt
    return p0, torch.cat([v_xy, v_z.unsqueeze(-1)], dim=-1), aim


class Launcher:
    """Per-world throw timers and flights for N worlds.

    Random mode draws throws from ``cfg`` on a timer re-armed at each launch (the next throw comes
    1–4 s after the previous one was launched, as in the release), with ``standing_fraction`` of
    worlds ball-free for the whole episode. A ball is *live* (``in_flight``) from its launch until
    ``max_flight`` s have passed, it left play (15 m away), or the next throw replaced it: any
    contact with the robot while live is a hit, also after a bounce. ``set_schedule`` switches to
    replay: world i fires throws[i, k] after delays[i, k] seconds, counted from the end of the
    previous flight, then no more. State tensors are updated in place (their storage never
    changes), so a step can be captured as a CUDA graph.
    """

    def __init__(self, cfg: ThrowCfg, num_worlds: int, device, gen: torch.Generator, control_dt: float):
        self.cfg = cfg
        self.n = num_worlds
        self.device = device
        self.gen = gen
        self.dt = control_dt
        z = lambda dtype=torch.float32: torch.zeros(num_worlds, dtype=dtype, device=device)  # noqa: E731
        self.in_flight = z(torch.bool)
        """(N,) a thrown ball is live (in play)."""
        self.standing = z(torch.bool)
        """(N,) ball-free standing world for this episode."""
        self.timer = z()
        """(N,) seconds until the next throw."""
        self.flight_elapsed = z()
        """(N,) seconds since the current launch."""
        self.throws_fired = z(torch.long)
        """(N,) throws launched this episode."""
        self.launched = z(torch.bool)
        """(N,) a throw was launched during the last update."""
        self.ended = z(torch.bool)
        """(N,) a flight ended during the last update (time up, out of play, or replaced)."""
        self.aim_w = torch.zeros(num_worlds, 3, device=device)
        """(N, 3) world aim point of the current/last throw."""
        self.flight_time = z()
        """(N,) planned flight time of the current/last throw."""
        self.up = z(torch.bool)
        self._schedule: Throws | None = None
        self._delays: torch.Tensor | None = None
        self._next = z(torch.long)

    # ------------------------------------------------------------------ schedule

    def set_schedule(self, throws: Throws, delays: torch.Tensor) -> None:
        """Replay mode: ``throws`` with fields shaped (N, K, …) and ``delays`` (N, K) in seconds.

        Delay k counts from the start of the episode (k = 0) or from the end of flight k − 1.
        """
        if delays.shape[0] != self.n:
            raise ValueError(f"schedule has {delays.shape[0]} worlds, launcher has {self.n}")
        self._schedule = throws.to(self.device)
        self._delays = delays.to(self.device, torch.float32)

    def _draw_timer(self, mask: torch.Tensor) -> torch.Tensor:
        if self._schedule is not None:
            k = self._next.clamp(max=self._delays.shape[1] - 1)
            t = self._delays.gather(1, k.unsqueeze(1)).squeeze(1)
            t = torch.where(self._next < self._delays.shape[1], t, torch.full_like(t, float("inf")))
        else:
            lo, hi = self.cfg.interval
            t = lo + (hi - lo) * torch.rand(self.n, generator=self.gen, device=self.device)
        return torch.where(mask, t, self.timer)

    def _next_throws(self) -> Throws:
        if self._schedule is not None:
            k = self._next.clamp(max=self._delays.shape[1] - 1)
            rows = torch.arange(self.n, device=self.device)
            return self._schedule.index((rows, k))
        return sample_throws(self.n, self.cfg, self.gen, self.device)

    # ------------------------------------------------------------------ per step

    def reset(self, mask: torch.Tensor) -> None:
        """New episode for the worlds in ``mask``: ball parked, timers drawn, standing flags drawn."""
        self.in_flight &= ~mask
        self.flight_elapsed.masked_fill_(mask, 0.0)
        self.throws_fired.masked_fill_(mask, 0)
        self._next.masked_fill_(mask, 0)
        if self._schedule is None:
            standing = torch.rand(self.n, generator=self.gen, device=self.device) < self.cfg.standing_fraction
        else:
            standing = torch.zeros_like(self.standing)
        self.standing.copy_(torch.where(mask, standing, self.standing))
        self.timer.copy_(self._draw_timer(mask))

    def update(self, ball_pos_w: torch.Tensor, base_xy: torch.Tensor, yaw: torch.Tensor,
               base_vel_xy: torch.Tensor, physics_dt: float):
        """Advance timers and flights by one control step after physics.

        Returns ``(launch_mask, pos_w, vel_w, radius, park_mask)``: the worlds to (re)write the ball
        of — launched now, or parked (flight over, no new launch).
        """
        self.flight_elapsed.copy_(torch.where(self.in_flight, self.flight_elapsed + self.dt, self.flight_elapsed))
        far = torch.linalg.norm(ball_pos_w[:, :2] - base_xy, dim=-1) > 15.0
        end = self.in_flight & (far | (self.flight_elapsed > self.cfg.max_flight))
        self.in_flight &= ~end
        replay = self._schedule is not None  # host-side mode, fixed between set_schedule calls
        if replay:  # delay k counts from the end of flight k − 1
            self._next += end.long()
            self.timer.copy_(self._draw_timer(end))
            waiting = ~self.in_flight & ~self.standing & ~end
        else:  # the timer runs from one launch to the next, ball live or not
            waiting = ~self.standing
        self.timer.copy_(torch.where(waiting, self.timer - self.dt, self.timer))
        fire = waiting & (self.timer < 0.5 * self.dt)  # the control step nearest the delay
        end = end | (fire & self.in_flight)  # a live ball replaced by the next throw
        if not replay:
            self.timer.copy_(self._draw_timer(fire))
        self.ended.copy_(end)
        throws = self._next_throws()
        lead = base_vel_xy if (self.cfg.velocity_lead and not replay) else None
        pos_w, vel_w, aim_w = launch_state(throws, base_xy, yaw, lead, physics_dt)
        m3 = fire.unsqueeze(-1)
        self.aim_w.copy_(torch.where(m3, aim_w, self.aim_w))
        self.flight_time.copy_(torch.where(fire, throws.flight_time, self.flight_time))
        self.up.copy_(torch.where(fire, throws.up, self.up))
        self.in_flight |= fire
        self.flight_elapsed.masked_fill_(fire, 0.0)
        self.throws_fired += fire.long()
        self.launched.copy_(fire)
        return fire, pos_w, vel_w, throws.radius, end & ~fire
