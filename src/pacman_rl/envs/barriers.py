"""Barriers between the robot's links and the ball: Link-CBF, Joint-CBF (constraint, projection), +filter.

Owns (SPEC §6):
- ``LinkTable``: the robot's collision geoms (group 3) as a set of body-fixed spheres ("points"),
  each with an effective radius (geom radius + margin), built once from the compiled ``MjModel``;
  plus the (body × actuated joint) ancestor mask the Jacobians need;
- ``robot_frames`` / ``frames_from_mjdata``: the kinematic quantities the barriers read, as zero-copy
  views of MuJoCo-Warp ``Data`` (or float64 copies of CPU MuJoCo ``MjData`` for checks and deploy);
- ``link_points``: world positions and velocities of the points;
- ``link_cbf``: the Link-CBF reward term ``r_clear``;
- ``point_jacobian`` / ``joint_cbf`` / ``project_halfspace``: the Joint-CBF constraint on the joint
  velocities, its minimum-norm projection, the two shaping terms and the +filter target.

Everything per step is batched over worlds N and points P with torch: no Python loop over worlds
or links, no host sync (no ``.item()``, no branching on tensor values), so it runs inside the
env's step on CUDA as fused torch work. Only ``robot_frames`` touches warp (imported there): the
deploy loop's +filter (``deploy/joint_filter.py``) runs the rest on CPU MuJoCo data. This module
must not write simulator state, draw throws, hold per-world state between steps or know reward
weights: the env combines its outputs.

Conventions: ``_w`` tensors are in the world frame; joint tensors are in policy order (29, the
order of ``SceneIndex.joint_qvel``); ``gate`` (N,) bool says where a thrown ball is a threat
(``threat_gate``); outside the gate every barrier output that feeds a reward or an action is
exactly 0 (rewards) or the unmodified input (actions).
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple

import mujoco
import numpy as np
import torch

from pacman_rl.config import BarrierCfg
from pacman_rl.rotations import velocity_at
from pacman_rl.sim.scene import ROBOT_COLLISION_GROUP, SceneIndex

# ---------------------------------------------------------------------------- defaults

_DEFAULTS = BarrierCfg()  # the documented defaults live in config.BarrierCfg
LINK_MARGIN = _DEFAULTS.margin
POINT_SPACING = _DEFAULTS.point_spacing
MIN_BALL_SPEED = _DEFAULTS.min_ball_speed
LINK_ALPHA = _DEFAULTS.link_alpha
LINK_CLIP = _DEFAULTS.link_clip
JOINT_ALPHA = _DEFAULTS.joint_alpha
JOINT_BUFFER = _DEFAULTS.buffer
URGENCY_MAX = _DEFAULTS.urgency_max
URGENCY_TIME = _DEFAULTS.urgency_time
SAFE_DISTANCE = _DEFAULTS.safe_distance
ETA_EPS = 1e-9
"""‖η‖² below this means the constraint cannot be steered by the joints (e.g. the most threatened
point is on the pelvis, which no actuated joint moves): the projection then leaves v_des as is."""


# ---------------------------------------------------------------------------- link table

_SPHERE, _CAPSULE = int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE)


def _capsule_axis(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Body-frame centre, unit axis and half-length of geom ``g`` (a sphere has half-length 0)."""
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, model.geom_quat[g])
    axis = rot.reshape(3, 3)[:, 2]  # the capsule's local z
    half = float(model.geom_size[g, 1]) if model.geom_type[g] == _CAPSULE else 0.0
    return model.geom_pos[g].astype(np.float64), axis, half


def _segment_distance(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``x`` to segment ``ab``."""
    ab = b - a
    t = np.clip(np.dot(x - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(x - (a + t * ab)))


def _merge_capsules(model: mujoco.MjModel, geoms: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """One capsule enclosing several on one body: the longest one's segment, radius to cover all.

    Distance to a segment is convex, so the farthest point of a member capsule from the spine lies
    at one of its end caps: radius = max over members of (end-point distance + member radius).
    Returns the spine end points (2, 3) and the enclosing radius.
    """
    ends, radii = [], []
    for g in geoms:
        c, axis, half = _capsule_axis(model, int(g))
        ends.append((c - half * axis, c + half * axis))
        radii.append(float(model.geom_size[g, 0]))
    spine = max(range(len(ends)), key=lambda k: np.linalg.norm(ends[k][1] - ends[k][0]))
    a, b = ends[spine]
    radius = max(_segment_distance(e, a, b) + r for (e0, e1), r in zip(ends, radii) for e in (e0, e1))
    return np.stack([a, b]), radius


def _segment_points(a: np.ndarray, b: np.ndarray, rho: float, spacing: float) -> np.ndarray:
    """Points from ``a`` to ``b`` (both ends included), at most ``spacing * rho`` apart → (K, 3)."""
    length = float(np.linalg.norm(b - a))
    k = 1 if length < 1e-9 else max(2, math.ceil(length / (spacing * rho)) + 1)
    t = np.linspace(0.0, 1.0, k) if k > 1 else np.array([0.5])
    return a[None] + t[:, None] * (b - a)[None]


class LinkTable:
    """The robot's collision geometry as P body-fixed spheres, and the joint ancestry of each body.

    Tensors (on ``device``):
        body: (P,) long, body id of each point.
        local_pos: (P, 3) point in its body's frame, m.
        radius: (P,) effective radius ρ_i = collision radius + margin, m.
        geom_radius: (P,) the collision radius alone (a merged foot: its enclosing radius), m.
        joint_ids: (29,) long, MuJoCo joint ids of the actuated joints, policy order.
        body_joint_mask: (nbody, 29) bool, actuated joint j moves body b (j's body is b or an ancestor).
        point_joint_mask: (P, 29) bool, ``body_joint_mask[body]``.
    Plain data: ``body_names``, ``geom_names`` (P,) strings, ``root_body``, ``margin``.

    Spheres are centres of collision spheres, or points along capsule segments (ends included,
    spaced ≤ ``spacing`` · ρ so consecutive spheres overlap). With ``merge_feet`` the seven thin
    capsules of each foot sole become one enclosing capsule (4 points instead of ~20 per foot).
    """

    def __init__(self, body, local_pos, radius, geom_radius, body_names, geom_names, joint_ids,
                 body_joint_mask, root_body: int, margin: float):
        self.body = body
        self.local_pos = local_pos
        self.radius = radius
        self.geom_radius = geom_radius
        self.body_names = tuple(body_names)
        self.geom_names = tuple(geom_names)
        self.joint_ids = joint_ids
        self.body_joint_mask = body_joint_mask
        self.point_joint_mask = body_joint_mask[body]
        self.root_body = int(root_body)
        self.margin = float(margin)

    @property
    def num_points(self) -> int:
        return int(self.body.shape[0])

    @staticmethod
    def from_model(model: mujoco.MjModel, index: SceneIndex | None = None, margin: float = LINK_MARGIN,
                   merge_feet: bool = True, spacing: float = POINT_SPACING, device: str | torch.device = "cpu",
                   dtype: torch.dtype = torch.float32) -> LinkTable:
        """Build the table from the compiled scene (run once, at env construction)."""
        index = index or SceneIndex.from_model(model)

        def name(obj, i):
            return mujoco.mj_id2name(model, obj, int(i)) or f"#{int(i)}"

        groups: list[np.ndarray] = []
        merged = {int(g) for feet in index.foot_geoms for g in feet} if merge_feet else set()
        if merge_feet:
            groups.extend(np.asarray(feet) for feet in index.foot_geoms if len(feet))
        groups.extend(np.array([g]) for g in index.robot_geoms if int(g) not in merged)
        groups.sort(key=lambda gs: int(gs.min()))  # MJCF order: pelvis first, limbs depth-first

        body, local, radius, geom_r, body_names, geom_names = [], [], [], [], [], []
        for gs in groups:
            for g in gs:
                if model.geom_group[g] != ROBOT_COLLISION_GROUP or int(model.geom_type[g]) not in (
                        _SPHERE, _CAPSULE):
                    raise ValueError(f"geom {name(mujoco.mjtObj.mjOBJ_GEOM, g)!r}: the link table "
                                     "takes group-3 spheres and capsules only")
            b = int(model.geom_bodyid[gs[0]])
            if len(gs) > 1:
                seg, r = _merge_capsules(model, gs)
                prefix = os.path.commonprefix([name(mujoco.mjtObj.mjOBJ_GEOM, g) for g in gs])
                label = f"{prefix}*_merged({len(gs)})"
            else:
                c, axis, half = _capsule_axis(model, int(gs[0]))
                seg, r = np.stack([c - half * axis, c + half * axis]), float(model.geom_size[gs[0], 0])
                label = name(mujoco.mjtObj.mjOBJ_GEOM, gs[0])
            rho = r + margin
            pts = _segment_points(seg[0], seg[1], rho, spacing)
            for p in pts:
                body.append(b)
                local.append(p)
                radius.append(rho)
                geom_r.append(r)
                body_names.append(name(mujoco.mjtObj.mjOBJ_BODY, b))
                geom_names.append(label)

        # Ancestor mask: actuated joint k moves body b when k's body lies on b's chain to the world.
        joint_ids = model.dof_jntid[index.joint_qvel]  # (29,)
        joint_body = model.jnt_bodyid[joint_ids]
        mask = np.zeros((model.nbody, len(joint_ids)), dtype=bool)
        for b in range(model.nbody):
            chain, a = set(), b
            while a > 0:
                chain.add(a)
                a = int(model.body_parentid[a])
            mask[b] = [int(jb) in chain for jb in joint_body]

        f = dict(device=device, dtype=dtype)
        i = dict(device=device, dtype=torch.long)
        return LinkTable(
            body=torch.tensor(body, **i), local_pos=torch.tensor(np.array(local), **f),
            radius=torch.tensor(radius, **f), geom_radius=torch.tensor(geom_r, **f),
            body_names=body_names, geom_names=geom_names, joint_ids=torch.tensor(joint_ids, **i),
            body_joint_mask=torch.tensor(mask, device=device), root_body=index.root_body, margin=margin)

    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None) -> LinkTable:
        """A copy with float tensors cast to ``dtype`` and everything moved to ``device``."""
        def f(x):
            return x.to(device=device, dtype=dtype or x.dtype)

        def i(x):
            return x.to(device=device)

        return LinkTable(i(self.body), f(self.local_pos), f(self.radius), f(self.geom_radius),
                         self.body_names, self.geom_names, i(self.joint_ids), i(self.body_joint_mask),
                         self.root_body, self.margin)

    def describe(self) -> str:
        """One line per point: index, body, geom, body-frame position, effective radius."""
        lines = [f"LinkTable: {self.num_points} points, margin {self.margin:.3f} m",
                 f"{'#':>3}  {'body':<26}{'geom':<32}{'local x':>9}{'y':>9}{'z':>9}{'rho':>8}"]
        for k in range(self.num_points):
            x, y, z = (round(c, 6) + 0.0 for c in self.local_pos[k].tolist())  # no "-0.0000"
            lines.append(f"{k:>3}  {self.body_names[k]:<26}{self.geom_names[k]:<32}"
                         f"{x:>9.4f}{y:>9.4f}{z:>9.4f}{float(self.radius[k]):>8.4f}")
        return "\n".join(lines)


# ---------------------------------------------------------------------------- kinematics


class RobotFrames(NamedTuple):
    """The kinematic state the barriers read, world frame, all at one instant."""

    body_pos_w: torch.Tensor
    """(N, nbody, 3) body origins (``xpos``)."""
    body_rot_w: torch.Tensor
    """(N, nbody, 3, 3) body orientations, body → world (``xmat``)."""
    body_vel_w: torch.Tensor
    """(N, nbody, 6) (angular, linear) velocity about the robot root's subtree com (``cvel``)."""
    root_com_w: torch.Tensor
    """(N, 3) the point ``cvel``'s linear part refers to: ``subtree_com`` of the robot's root body."""
    joint_anchor_w: torch.Tensor
    """(N, njnt, 3) joint anchors (``xanchor``), all joints in MuJoCo order."""
    joint_axis_w: torch.Tensor
    """(N, njnt, 3) joint axes (``xaxis``), unit vectors."""


def robot_frames(sim, root_body: int) -> RobotFrames:
    """Zero-copy torch views of a ``BatchedSim``'s MuJoCo-Warp Data (float32).

    The views alias the simulator's arrays, which ``step``/``forward`` refresh in place, so the
    result can be built once at env construction and reused every step.
    """
    import warp as wp  # here only: the robot side (deploy/joint_filter.py) runs the rest without warp

    d = sim.data
    t = wp.to_torch
    return RobotFrames(t(d.xpos), t(d.xmat), t(d.cvel), t(d.subtree_com)[:, root_body],
                       t(d.xanchor), t(d.xaxis))


def frames_from_mjdata(data: mujoco.MjData, root_body: int, dtype: torch.dtype = torch.float64,
                       device: str | torch.device = "cpu") -> RobotFrames:
    """The same quantities from CPU MuJoCo (after ``mj_forward``), as N = 1 tensors (copies)."""
    def t(x, *shape):
        return torch.tensor(np.asarray(x).reshape(1, *shape), dtype=dtype, device=device)

    nbody = data.xpos.shape[0]
    njnt = data.xanchor.shape[0]
    return RobotFrames(t(data.xpos, nbody, 3), t(data.xmat, nbody, 3, 3), t(data.cvel, nbody, 6),
                       t(data.subtree_com[root_body], 3), t(data.xanchor, njnt, 3), t(data.xaxis, njnt, 3))


def link_points(table: LinkTable, frames: RobotFrames) -> tuple[torch.Tensor, torch.Tensor]:
    """World position and velocity of every point: p = x_b + R_b ℓ, v = v_com + ω × (p − com).

    Returns (pos (N, P, 3), vel (N, P, 3)).
    """
    pos_b = frames.body_pos_w[:, table.body]  # (N, P, 3)
    rot_b = frames.body_rot_w[:, table.body]  # (N, P, 3, 3)
    pos = pos_b + (rot_b @ table.local_pos.unsqueeze(-1)).squeeze(-1)  # (N, P, 3)
    cvel = frames.body_vel_w[:, table.body]  # (N, P, 6)
    vel = velocity_at(cvel, pos, frames.root_com_w.unsqueeze(1))
    return pos, vel


def threat_gate(in_flight: torch.Tensor, ball_vel_w: torch.Tensor, min_speed: float = MIN_BALL_SPEED,
                ball_rel_w: torch.Tensor | None = None, sensing_range: float = math.inf) -> torch.Tensor:
    """(N,) bool: a thrown ball is live (``in_flight`` (N,)), its horizontal speed is at least
    ``min_speed`` (the release's gate), and — where ``ball_rel_w`` (N, 3), the ball relative to the
    pelvis, is given — it is within ``sensing_range``."""
    gate = in_flight.bool() & (ball_vel_w[..., :2].norm(dim=-1) >= min_speed)
    if ball_rel_w is not None:
        gate = gate & (ball_rel_w.norm(dim=-1) <= sensing_range)
    return gate


# ---------------------------------------------------------------------------- Link-CBF


class LinkCBF(NamedTuple):
    """Link-CBF outputs (SPEC §6)."""

    r_clear: torch.Tensor
    """(N,) reward term min_i clip(ḣ_i + α h_i, −c, 0) ∈ [−c, 0]; exactly 0 outside the gate."""
    point: torch.Tensor
    """(N,) long, argmin_i (ḣ_i + α h_i): the most threatened point (unclipped, so ties at −c are
    broken by the real value)."""
    h: torch.Tensor
    """(N, P) linear clearance ‖p_b − p_i‖ − (ρ_b + ρ_i), m."""
    h_dot: torch.Tensor
    """(N, P) its time derivative (p_b − p_i)ᵀ(v_b − v_i)/‖p_b − p_i‖, m/s."""


def link_clearance(ball_pos_w, ball_vel_w, ball_radius, point_pos_w, point_vel_w, point_radius):
    """Linear clearance h (N, P) and its rate ḣ (N, P) of every point to the ball.

    Shapes: ball_pos_w/ball_vel_w (N, 3), ball_radius (N,), point_pos_w/point_vel_w (N, P, 3),
    point_radius (P,).
    """
    rel = ball_pos_w.unsqueeze(1) - point_pos_w  # (N, P, 3)
    dist = rel.norm(dim=-1).clamp_min(1e-9)  # (N, P)
    h = dist - (ball_radius.unsqueeze(-1) + point_radius)
    h_dot = (rel * (ball_vel_w.unsqueeze(1) - point_vel_w)).sum(-1) / dist
    return h, h_dot


def link_cbf(ball_pos_w: torch.Tensor, ball_vel_w: torch.Tensor, ball_radius: torch.Tensor,
             point_pos_w: torch.Tensor, point_vel_w: torch.Tensor, point_radius: torch.Tensor,
             gate: torch.Tensor, alpha: float = LINK_ALPHA, clip: float = LINK_CLIP) -> LinkCBF:
    """Link-CBF reward ``r_clear`` (N,) and its pieces; see ``link_clearance`` for shapes.

    min_i clip(x_i, −c, 0) = clip(min_i x_i, −c, 0) because clip is monotonic, so the term is one
    min and one clamp; the argmin comes from the unclipped values.
    """
    h, h_dot = link_clearance(ball_pos_w, ball_vel_w, ball_radius, point_pos_w, point_vel_w, point_radius)
    value, point = (h_dot + alpha * h).min(dim=-1)  # (N,)
    r_clear = torch.where(gate, value.clamp(-clip, 0.0), torch.zeros_like(value))
    return LinkCBF(r_clear, point, h, h_dot)


# ---------------------------------------------------------------------------- Joint-CBF


def point_jacobian(point_pos_w: torch.Tensor, joint_mask: torch.Tensor, joint_anchor_w: torch.Tensor,
                   joint_axis_w: torch.Tensor) -> torch.Tensor:
    """Positional Jacobian of world points w.r.t. the actuated hinge velocities.

    Column j = a_j × (p − x_j) where joint j moves the point's body (``joint_mask``), else 0.
    Shapes broadcast: point_pos_w (…, 3), joint_mask (…, J) bool, anchors and axes (…, J, 3)
    → (…, 3, J).
    """
    cols = torch.cross(joint_axis_w, point_pos_w.unsqueeze(-2) - joint_anchor_w, dim=-1)  # (…, J, 3)
    cols = cols * joint_mask.unsqueeze(-1).to(cols.dtype)
    return cols.transpose(-1, -2)


def link_jacobian(table: LinkTable, frames: RobotFrames, point: torch.Tensor,
                  point_pos_w: torch.Tensor) -> torch.Tensor:
    """Jacobian (N, 3, 29) of point ``point`` (N,) long, at world position ``point_pos_w`` (N, 3)."""
    anchor = frames.joint_anchor_w[:, table.joint_ids]  # (N, 29, 3)
    axis = frames.joint_axis_w[:, table.joint_ids]  # (N, 29, 3)
    return point_jacobian(point_pos_w, table.point_joint_mask[point], anchor, axis)


def urgency_margin(time_to_contact: torch.Tensor, delta_max: float = URGENCY_MAX,
                   t_alert: float = URGENCY_TIME) -> torch.Tensor:
    """δ = δ_max [1 − T / T_alert]₊ (N,); T = inf (not closing) gives 0."""
    return delta_max * (1.0 - time_to_contact / t_alert).clamp_min(0.0)


def project_halfspace(v_des: torch.Tensor, eta: torch.Tensor, b: torch.Tensor, gate: torch.Tensor,
                      eps: float = ETA_EPS) -> torch.Tensor:
    """v* = v_des − [ηᵀv_des − b]₊ / ‖η‖² · η: the closest point to v_des (N, J) of {v: ηᵀv ≤ b}.

    Applied where ``gate`` (N,) and ‖η‖² > eps; elsewhere v* = v_des exactly.
    """
    eta_sq = (eta * eta).sum(-1)  # (N,)
    excess = ((eta * v_des).sum(-1) - b).clamp_min(0.0)  # (N,)
    scale = torch.where(gate & (eta_sq > eps), excess / eta_sq.clamp_min(eps), torch.zeros_like(excess))
    return v_des - scale.unsqueeze(-1) * eta


class JointCBF(NamedTuple):
    """Joint-CBF outputs (SPEC §6); the constraint on joint velocities v is ηᵀv ≤ b."""

    h: torch.Tensor
    """(N, P) squared barrier ‖p_b − p_i‖² − D_i², D_i = ρ_b + ρ_i + d_buf, m²."""
    clearance: torch.Tensor
    """(N, P) linear clearance ‖p_b − p_i‖ − (ρ_b + ρ_i), m (no buffer)."""
    h_min: torch.Tensor
    """(N,) min_i clearance, m."""
    point: torch.Tensor
    """(N,) long, i* = argmin_i h_i."""
    r: torch.Tensor
    """(N, 3) p_b − p_{i*}, m."""
    jacobian: torch.Tensor
    """(N, 3, 29) positional Jacobian of p_{i*} w.r.t. the actuated joint velocities."""
    eta: torch.Tensor
    """(N, 29) η = 2 Jᵀ r."""
    b: torch.Tensor
    """(N,) b = α h_{i*} + 2 rᵀ ṗ_b − δ, m²/s."""
    time_to_contact: torch.Tensor
    """(N,) T = clearance_{i*} / closing speed (relative to the moving point), s; inf if not closing."""
    delta: torch.Tensor
    """(N,) urgency margin δ, m²/s."""
    v_des: torch.Tensor
    """(N, 29) desired joint velocity (q_target − q)/Δt, rad/s."""
    v_star: torch.Tensor
    """(N, 29) projected velocity (= v_des outside the gate or where the constraint holds)."""
    acting: torch.Tensor
    """(N,) bool, the projection changed v_des (gate on and ηᵀv_des > b)."""
    r_correction: torch.Tensor
    """(N,) correction term −‖v* − v_des‖² / n_j (≤ 0; 0 outside the gate)."""
    r_buffer: torch.Tensor
    """(N,) buffer term ``−𝟙[gate] [d_safe − h_min]₊²`` (≤ 0), m²."""
    target: torch.Tensor
    """(N, 29) +filter position target q + v* Δt (= q_target exactly where the projection is idle)."""


def joint_cbf(table: LinkTable, frames: RobotFrames, point_pos_w: torch.Tensor, point_vel_w: torch.Tensor,
              ball_pos_w: torch.Tensor, ball_vel_w: torch.Tensor, ball_radius: torch.Tensor,
              gate: torch.Tensor, joint_pos: torch.Tensor, joint_target: torch.Tensor, dt: float,
              alpha: float = JOINT_ALPHA, d_buf: float = JOINT_BUFFER, delta_max: float = URGENCY_MAX,
              t_alert: float = URGENCY_TIME, d_safe: float = SAFE_DISTANCE, eps: float = ETA_EPS) -> JointCBF:
    """Joint-CBF constraint, projection, shaping terms and +filter target.

    Shapes: point_pos_w/point_vel_w (N, P, 3) from ``link_points``; ball_pos_w/ball_vel_w (N, 3);
    ball_radius (N,); gate (N,) bool; joint_pos/joint_target (N, 29) policy order; dt the control
    step, s.

    The constraint follows from ḣ + α h ≥ δ for the squared barrier of i*, with the point moved by
    the joints only (ṗ_{i*} ≈ J v; the floating base's motion is not a decision variable):
    ḣ = 2 rᵀ(ṗ_b − J v) ⇒ ηᵀ v ≤ b with η = 2 Jᵀ r, b = α h + 2 rᵀ ṗ_b − δ.
    """
    n = ball_pos_w.shape[0]
    rows = torch.arange(n, device=ball_pos_w.device)
    rel = ball_pos_w.unsqueeze(1) - point_pos_w  # (N, P, 3)
    dist = rel.norm(dim=-1)  # (N, P)
    contact = ball_radius.unsqueeze(-1) + table.radius  # (N, P)
    h = dist.square() - (contact + d_buf).square()
    clearance = dist - contact
    h_min = clearance.min(dim=-1).values
    point = h.argmin(dim=-1)  # (N,)

    r = rel[rows, point]  # (N, 3)
    h_star = h[rows, point]
    jac = link_jacobian(table, frames, point, point_pos_w[rows, point])  # (N, 3, 29)
    eta = 2.0 * (jac.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)  # (N, 29)

    dist_star = dist[rows, point].clamp_min(1e-9)
    closing = -(r * (ball_vel_w - point_vel_w[rows, point])).sum(-1) / dist_star  # (N,) m/s
    gap = clearance[rows, point].clamp_min(0.0)
    ttc = torch.where(closing > 1e-6, gap / closing.clamp_min(1e-6), torch.full_like(gap, math.inf))
    delta = urgency_margin(ttc, delta_max, t_alert)
    b = alpha * h_star + 2.0 * (r * ball_vel_w).sum(-1) - delta

    v_des = (joint_target - joint_pos) / dt
    v_star = project_halfspace(v_des, eta, b, gate, eps)
    correction = v_star - v_des  # exactly 0 where idle
    acting = (correction != 0).any(dim=-1)
    r_correction = -correction.square().sum(-1) / v_des.shape[-1]
    r_buffer = -gate.to(h_min.dtype) * (d_safe - h_min).clamp_min(0.0).square()
    target = joint_target + correction * dt  # = q + v* Δt, bit-exact q_target where idle
    return JointCBF(h, clearance, h_min, point, r, jac, eta, b, ttc, delta, v_des, v_star, acting,
                    r_correction, r_buffer, target)
