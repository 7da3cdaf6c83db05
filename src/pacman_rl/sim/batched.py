"""BatchedSim: N worlds of the dodgeball scene on MuJoCo-Warp, with zero-copy torch views.

Owns the mjwarp ``Model``/``Data``, the control step (``substeps`` physics steps, each optionally
preceded by the release's motor model, plus the contact read-outs the environment needs, captured
as one warp graph: a CUDA graph on the GPU, a recorded launch stream on the CPU), masked in-place
writes of state, and the per-world model parameters (ball radius, geom friction, body com offsets).
It knows nothing of rewards, throws or policies.

State read after ``step()``: ``qpos``/``qvel`` are the integrated state; body poses (``xpos``,
``xquat``) and com velocities (``cvel``) are refreshed from that state at the end of the step
(``refresh``), so every view describes the same instant. Contacts describe the last substep.
"""

from __future__ import annotations

import contextlib
import warnings

import mujoco
import mujoco_warp as mjw
import numpy as np
import torch
import warp as wp

from pacman_rl.robot import g1
from pacman_rl.sim.scene import SceneIndex, default_qpos

wp.config.log_level = wp.LOG_WARNING  # no per-module load lines

GEOM_OTHER, GEOM_ROBOT, GEOM_LEFT_FOOT, GEOM_RIGHT_FOOT, GEOM_BALL, GEOM_FLOOR = range(6)


@wp.kernel
def _latch_ball_contacts(
    nacon: wp.array(dtype=int),
    contact_geom: wp.array(dtype=wp.vec2i),
    contact_dist: wp.array(dtype=float),
    contact_worldid: wp.array(dtype=int),
    geom_kind: wp.array(dtype=int),
    ball_hit: wp.array(dtype=int),
    ball_floor: wp.array(dtype=int),
):
    """OR into per-world flags: the ball touches a robot geom / the floor in this substep."""
    i = wp.tid()
    if i >= nacon[0] or contact_dist[i] > 0.0:
        return
    g = contact_geom[i]
    if g[0] < 0 or g[1] < 0:
        return
    k0 = geom_kind[g[0]]
    k1 = geom_kind[g[1]]
    other = k1
    if k1 == GEOM_BALL:
        other = k0
    elif k0 != GEOM_BALL:
        return
    w = contact_worldid[i]
    if other == GEOM_ROBOT or other == GEOM_LEFT_FOOT or other == GEOM_RIGHT_FOOT:
        ball_hit[w] = 1
    elif other == GEOM_FLOOR:
        ball_floor[w] = 1


@wp.kernel
def _contact_summary(
    opt_cone: int,
    nacon: wp.array(dtype=int),
    contact_geom: wp.array(dtype=wp.vec2i),
    contact_dist: wp.array(dtype=float),
    contact_worldid: wp.array(dtype=int),
    contact_frame: wp.array(dtype=wp.mat33),
    contact_friction: wp.array(dtype=mjw._src.types.vec5),
    contact_dim: wp.array(dtype=int),
    contact_efc_address: wp.array2d(dtype=int),
    contact_adhesion: wp.array(dtype=float),
    efc_force: wp.array2d(dtype=float),
    njmax: int,
    geom_kind: wp.array(dtype=int),
    self_force_threshold: float,
    foot_contact: wp.array2d(dtype=int),
    self_contacts: wp.array(dtype=int),
):
    """Per world: which feet touch the floor, and how many self-contacts exceed the force limit."""
    i = wp.tid()
    if i >= nacon[0] or contact_dist[i] > 0.0:
        return
    g = contact_geom[i]
    if g[0] < 0 or g[1] < 0:
        return
    k0 = geom_kind[g[0]]
    k1 = geom_kind[g[1]]
    w = contact_worldid[i]
    if k0 == GEOM_FLOOR or k1 == GEOM_FLOOR:
        other = k0 + k1 - GEOM_FLOOR
        if other == GEOM_LEFT_FOOT:
            foot_contact[w, 0] = 1
        elif other == GEOM_RIGHT_FOOT:
            foot_contact[w, 1] = 1
        return
    robot0 = k0 == GEOM_ROBOT or k0 == GEOM_LEFT_FOOT or k0 == GEOM_RIGHT_FOOT
    robot1 = k1 == GEOM_ROBOT or k1 == GEOM_LEFT_FOOT or k1 == GEOM_RIGHT_FOOT
    if robot0 and robot1:
        f = mjw._src.support.contact_force_fn(
            opt_cone, contact_frame, contact_friction, contact_dim, contact_efc_address,
            contact_adhesion, efc_force, njmax, nacon, w, i, False)
        if f[0] > self_force_threshold:
            wp.atomic_add(self_contacts, w, 1)


@wp.kernel
def _motor_command(
    qpos: wp.array2d(dtype=float),
    qvel: wp.array2d(dtype=float),
    target: wp.array2d(dtype=float),
    joint_qpos: wp.array(dtype=int),
    joint_qvel: wp.array(dtype=int),
    kp: wp.array(dtype=float),
    kd: wp.array(dtype=float),
    torque_with: wp.array(dtype=float),
    torque_against: wp.array(dtype=float),
    friction_static: wp.array(dtype=float),
    friction_viscous: wp.array(dtype=float),
    friction_velocity: float,
    ctrl: wp.array2d(dtype=float),
    dof_damping: wp.array2d(dtype=float),
):
    """Per (world, joint): ``g1.motor_command`` in float32 — the servo ctrl that yields the clipped
    torque, and the joint damping whose damper force is the joint friction."""
    w, j = wp.tid()
    dof = joint_qvel[j]
    q = qpos[w, joint_qpos[j]]
    qd = qvel[w, dof]
    tau = kp[j] * (target[w, j] - q) - kd[j] * qd
    limit = torque_against[j]
    if tau * qd > 0.0:
        limit = torque_with[j]
    tau = wp.clamp(tau, -limit, limit)
    ctrl[w, j] = q + (tau + kd[j] * qd) / kp[j]
    x = qd / friction_velocity
    tanh_over_x = float(1.0)  # noqa: UP018 -- Warp kernel: the typed constructor declares a mutable float32 local
    if wp.abs(x) >= 1.0e-4:
        tanh_over_x = wp.tanh(x) / x
    dof_damping[w, dof] = friction_viscous[j] + friction_static[j] / friction_velocity * tanh_over_x


def init_warp() -> None:
    """Initialise Warp once. Unless ``pacman_rl.VERBOSE``: no start-up banner, and on a machine
    where torch sees no CUDA device the native library's "could not find the CUDA driver" warning
    (written straight to stderr while it loads) is dropped."""
    import os

    from warp._src import context

    import pacman_rl

    if context.runtime is not None:  # initialised already
        return
    wp.config.quiet = not pacman_rl.VERBOSE
    if pacman_rl.VERBOSE or torch.cuda.is_available():
        wp.init()
        return
    saved, devnull = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        wp.init()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


class NoCudaError(ValueError):
    """``cuda`` was asked for on a machine where torch or warp sees no CUDA device."""


def resolve_device(device: str, fix: str = "--set device=cpu, or device=auto") -> str:
    """``auto`` → ``cuda`` when a CUDA device is usable by both torch and warp, else ``cpu``;
    ``fix``: how the caller's user asks for the CPU (named by the error for ``cuda`` without one)."""
    if device not in ("auto", "cuda", "cpu"):
        raise ValueError(f"device: expected auto|cuda|cpu, got {device!r}")
    init_warp()
    cuda_ok = torch.cuda.is_available() and wp.is_cuda_available()
    if device == "auto":
        return "cuda" if cuda_ok else "cpu"
    if device == "cuda" and not cuda_ok:
        seen = "torch" if not torch.cuda.is_available() else "warp"
        raise NoCudaError(f"device cuda asked for, but {seen} sees no CUDA device on this machine: use {fix}")
    return device


OVERFLOWS = {
    "NEFC": ("more constraint rows than sim.njmax = {njmax} allocates", "sim.njmax={twice_njmax}"),
    "BROADPHASE": ("more contact candidates than sim.nconmax = {nconmax} allocates", "sim.nconmax={twice_nconmax}"),
    "NARROWPHASE": ("more contacts than sim.nconmax = {nconmax} allocates", "sim.nconmax={twice_nconmax}"),
}
"""The physics overflows ``BatchedSim.overflow_report`` names (mjwarp's own per-kernel prints of
them are off: they name mjwarp's fields, not this project's flags): what ran out, the flag."""


class BatchedSim:
    """N worlds of one ``MjModel`` on MuJoCo-Warp.

    Args:
        model: the compiled scene (``scene.build_model``).
        num_worlds: N.
        device: ``auto``, ``cuda`` or ``cpu``.
        substeps: physics steps per ``step()``.
        nconmax, njmax: contacts / constraint rows allocated per world.
        self_force_threshold: a self-contact counts in ``self_contacts`` above this normal force (N).
        graphs: replay each warp-launch sequence (physics step, refresh, render) as a captured warp
            graph: a CUDA graph on the GPU, a recorded launch stream replayed in C++ on the CPU
            (on a 2-core CPU the bare physics step ran 17× faster than Python launches at 4 worlds,
            1.7× at 64). False: launch every kernel from Python.
        motor_model: apply the release's actuator model (``g1.motor_command``: torque–speed limit
            and joint friction) before every physics substep, from the targets that ``step``
            stores in ``target``: it writes the joints' ``ctrl`` and their per-world damping
            (``dof_damping``). Pass ``SimCfg.motor_model``, and a model built with the same flag.
            False: ``ctrl`` is the plain clipped PD servo's target, exactly as without the model.
    """

    def __init__(self, model: mujoco.MjModel, num_worlds: int, device: str = "auto", substeps: int = 4,
                 nconmax: int = 48, njmax: int = 192, self_force_threshold: float = 10.0, graphs: bool = True,
                 motor_model: bool = False, camera_per_world: bool = False):
        self.mj_model = model
        self.graphs = graphs
        self.motor_model = motor_model
        self.num_worlds = num_worlds
        self.substeps = substeps
        self.index = SceneIndex.from_model(model)
        self.device = resolve_device(device)
        name = f"cuda:{torch.cuda.current_device()}" if self.device == "cuda" else "cpu"  # torchrun sets it per rank
        self.wp_device = wp.get_device(name)
        self.torch_device = torch.device(name)
        self.control_dt = model.opt.timestep * substeps
        self._self_force_threshold = float(self_force_threshold)

        mjd = mujoco.MjData(model)
        mjd.qpos[:] = default_qpos(model, self.index)
        mujoco.mj_forward(model, mjd)
        with wp.ScopedDevice(self.wp_device):
            batch = {"geom_size": num_worlds, "body_inertia": num_worlds, "geom_friction": num_worlds,
                     "body_ipos": num_worlds}
            if motor_model:
                batch["dof_damping"] = num_worlds  # the motor model's friction, rewritten per substep
            if camera_per_world:  # a randomised camera: each world its own mount pose and field of view
                batch.update(cam_pos=num_worlds, cam_quat=num_worlds, cam_fovy=num_worlds)
            self.model = mjw.put_model(model, batch_sizes=batch)
            # SPEC §1 fixes 10 solver and 20 line-search iterations: reaching them is not an overflow.
            self.model.opt.warn_overflow &= ~int(mjw.OverflowType.LS_ITERATIONS | mjw.OverflowType.ITERATIONS)
            for kind in OVERFLOWS:  # reported once per kind by overflow_report, naming the flag
                self.model.opt.warn_overflow &= ~int(getattr(mjw.OverflowType, kind))
            if mjd.nefc > njmax or mjd.ncon > nconmax:
                raise ValueError(f"sim.njmax = {njmax} / sim.nconmax = {nconmax} are below the {mjd.nefc} constraint "
                                 f"rows / {mjd.ncon} contacts of the initial stand: raise them (e.g. --set "
                                 f"sim.njmax={max(2 * mjd.nefc, njmax)} sim.nconmax={max(2 * mjd.ncon, nconmax)})")
            self.data = mjw.put_data(model, mjd, nworld=num_worlds, nconmax=nconmax, njmax=njmax)
            self._limits = {"njmax": njmax, "twice_njmax": 2 * njmax, "nconmax": nconmax,
                            "twice_nconmax": 2 * nconmax}
            kind = np.full(model.ngeom, GEOM_OTHER, dtype=np.int32)
            kind[self.index.robot_geoms] = GEOM_ROBOT
            kind[self.index.foot_geoms[0]] = GEOM_LEFT_FOOT
            kind[self.index.foot_geoms[1]] = GEOM_RIGHT_FOOT
            kind[self.index.ball_geom] = GEOM_BALL
            kind[self.index.floor_geom] = GEOM_FLOOR
            self._geom_kind = wp.array(kind, dtype=int)
            self._ball_hit = wp.zeros(num_worlds, dtype=int)
            self._ball_floor = wp.zeros(num_worlds, dtype=int)
            self._foot_contact = wp.zeros((num_worlds, 2), dtype=int)
            self._self_contacts = wp.zeros(num_worlds, dtype=int)
            if motor_model:
                self._target = wp.clone(self.data.ctrl)
                # the inputs of _motor_command after (qpos, qvel, target): (29,) addresses and numbers
                self._motor_params = [
                    wp.array(self.index.joint_qpos, dtype=int), wp.array(self.index.joint_qvel, dtype=int),
                    *(wp.array(x, dtype=float) for x in (g1.KP, g1.KD, g1.TORQUE_WITH, g1.TORQUE_AGAINST,
                                                         g1.FRICTION_STATIC, g1.FRICTION_VISCOUS)),
                    float(g1.FRICTION_VELOCITY)]

        d = self.data
        t = wp.to_torch
        # (N, nq) (N, nv) (N, nu): state and controls
        self.qpos, self.qvel, self.ctrl, self.qacc = t(d.qpos), t(d.qvel), t(d.ctrl), t(d.qacc)
        self.target = t(self._target) if motor_model else self.ctrl
        """(N, nu) the position targets of the last ``step`` (with ``motor_model`` off, ``ctrl``
        itself; on, ``ctrl[:, :29]`` holds the motor model's servo ctrl of the last substep)."""
        self.dof_damping = t(self.model.dof_damping)  # (N or 1, nv)
        """Joint damping, N·m·s/rad: per world with ``motor_model`` (its friction, rewritten before
        every substep: the damper force −damping·q̇ is the joint friction), else shared (1, nv)."""
        # (N, nbody, 3) (N, nbody, 4 wxyz) (N, nbody, 6 ang:lin about subtree com of the root)
        self.xpos, self.xquat, self.cvel = t(d.xpos), t(d.xquat), t(d.cvel)
        self.subtree_com = t(d.subtree_com)
        self.cam_xpos, self.cam_xmat = t(d.cam_xpos), t(d.cam_xmat)
        self.actuator_force = t(d.actuator_force)
        self.geom_size = t(self.model.geom_size)  # (N, ngeom, 3)
        self.body_inertia = t(self.model.body_inertia)  # (N, nbody, 3)
        self.geom_friction = t(self.model.geom_friction)  # (N, ngeom, 3) slide, spin, roll
        """Per-world geom friction (contacts mix it per world); write in place, no recompiling."""
        self.camera_per_world = camera_per_world
        self.cam_pos, self.cam_quat, self.cam_fovy = (t(self.model.cam_pos), t(self.model.cam_quat),
                                                      t(self.model.cam_fovy))
        """(N or 1, ncam, 3 / 4 / ·) the cameras' position and orientation (w x y z) on their body and
        vertical field of view, degrees: per world with ``camera_per_world`` (write in place)."""
        self.body_ipos = t(self.model.body_ipos)  # (N, nbody, 3)
        """Per-world body centre of mass in the body frame (kinematics reads it per world)."""
        # (N,) bool contact read-outs of the last step
        self.ball_hit = t(self._ball_hit)
        """The ball touched a robot collision geom in any substep of the last step."""
        self.ball_floor = t(self._ball_floor)
        """The ball touched the floor in any substep of the last step."""
        self.foot_contact = t(self._foot_contact)
        """(N, 2) left/right foot touching the floor at the last substep."""
        self.self_contacts = t(self._self_contacts)
        """(N,) robot self-contacts above the force threshold at the last substep."""

        self._default_qpos = torch.tensor(mjd.qpos, dtype=torch.float32, device=self.torch_device)
        self._graphs: dict[str, object] = {}
        self._recorded_by_torch = False

    def overflow_report(self) -> dict[str, str]:
        """The physics overflows since the last call (reads and clears the worlds' flags: one host
        sync, for the end of an iteration, never inside ``step``): kind → one line naming what ran
        out, in how many worlds, and the flag that raises it."""
        flags = wp.to_torch(self.data.overflow)
        seen = flags.clone().cpu()
        flags.zero_()
        out = {}
        for kind, (what, flag) in OVERFLOWS.items():
            bit = int(getattr(mjw.OverflowType, kind))
            worlds = int(((seen & bit) != 0).sum())
            if worlds:
                out[kind] = (f"{worlds} of {self.num_worlds} worlds needed {what.format(**self._limits)} (the "
                             f"excess was left out of the solve): raise it, e.g. --set {flag.format(**self._limits)}")
        return out

    # ------------------------------------------------------------------ stepping

    def _physics(self) -> None:
        d, m = self.data, self.model
        self._ball_hit.zero_()
        self._ball_floor.zero_()
        for _ in range(self.substeps):
            if self.motor_model:
                wp.launch(_motor_command, dim=(self.num_worlds, g1.NUM_JOINTS),
                          inputs=[d.qpos, d.qvel, self._target, *self._motor_params],
                          outputs=[d.ctrl, m.dof_damping])
            mjw.step(m, d)
            wp.launch(_latch_ball_contacts, dim=d.naconmax,
                      inputs=[d.nacon, d.contact.geom, d.contact.dist, d.contact.worldid, self._geom_kind,
                              self._ball_hit, self._ball_floor])
        self._foot_contact.zero_()
        self._self_contacts.zero_()
        wp.launch(_contact_summary, dim=d.naconmax,
                  inputs=[m.opt.cone, d.nacon, d.contact.geom, d.contact.dist, d.contact.worldid,
                          d.contact.frame, d.contact.friction, d.contact.dim, d.contact.efc_address,
                          d.contact.adhesion, d.efc.force, d.njmax, self._geom_kind,
                          self._self_force_threshold, self._foot_contact, self._self_contacts])
        self._refresh()

    def _refresh(self) -> None:
        mjw.kinematics(self.model, self.data)
        mjw.com_pos(self.model, self.data)
        # the head camera's pose (the renderer reads cam_xpos/cam_xmat): mjw.step leaves it at the
        # last substep's start, and a written state (a reset) does not move it at all
        mjw.camlight(self.model, self.data)
        mjw.com_vel(self.model, self.data)

    def run_graph(self, key: str, fn) -> None:
        """Run ``fn`` (warp launches only) on the sim's device; on CUDA ordered after the torch work
        queued before it and before the torch work queued after it. With ``graphs``, the first call
        runs ``fn`` (compiling and loading every kernel) and captures it as warp graph ``key``; later
        calls replay it. Inside ``recorded_by_torch`` the launches go straight into the enclosing
        torch CUDA graph instead."""
        with wp.ScopedDevice(self.wp_device):
            if self.device != "cuda":
                self._replay(key, fn)
                return
            torch_stream = torch.cuda.current_stream()
            if self._recorded_by_torch:
                # tell warp the stream is being captured (by torch), so that mjwarp's device-side loops
                # become conditional graph nodes instead of host-synchronising loops
                stream = wp.stream_from_torch(torch_stream)
                # no sync on enter: a wait on warp's own (uncaptured) stream would invalidate the
                # capture (CUDA error 905, seen on an H200)
                with wp.ScopedStream(stream, sync_enter=False):
                    wp.capture_begin(stream=stream, external=True)
                    try:
                        fn()
                    finally:
                        wp.capture_end(stream=stream)
                return
            # warp cannot capture on torch's legacy default stream: run on warp's stream, fenced by events
            warp_stream = wp.get_stream()
            warp_stream.wait_stream(wp.stream_from_torch(torch_stream))
            self._replay(key, fn)
            torch_stream.wait_stream(torch.cuda.ExternalStream(warp_stream.cuda_stream))

    def _replay(self, key: str, fn) -> None:
        if not self.graphs:
            fn()
        elif key not in self._graphs:
            fn()  # this call's work, which also compiles and loads every kernel
            self._graphs[key] = self._capture(key, fn)  # recorded, not run
        elif self._graphs[key] is None:
            fn()
        else:
            wp.capture_launch(self._graphs[key])

    @staticmethod
    def _capture(key: str, fn):
        """Warp graph of ``fn``'s launches, or None (run eagerly from then on) where capture fails."""
        try:
            with wp.ScopedCapture() as capture:
                fn()
            return capture.graph
        except Exception as err:  # noqa: BLE001 - any capture failure: fall back to eager launches
            warnings.warn(f"warp graph capture of '{key}' failed ({type(err).__name__}: {err}); "
                          "running it eagerly", RuntimeWarning, stacklevel=3)
            return None

    @contextlib.contextmanager
    def recorded_by_torch(self):
        """While active, ``run_graph`` launches its kernels directly (for capture by ``torch.cuda.graph``)."""
        self._recorded_by_torch = True
        try:
            yield
        finally:
            self._recorded_by_torch = False

    def step(self, q_target: torch.Tensor | None = None) -> None:
        """One control step: store the (N, nu) position targets (None: keep the last), run
        ``substeps`` physics steps. With ``motor_model`` the targets go to ``target`` and ``ctrl``
        (non-joint actuators, e.g. the gimbal servo, keep theirs); the model then rewrites the 29
        joint columns of ``ctrl`` before every substep."""
        if q_target is not None:
            self.target.copy_(q_target)
            if self.motor_model:
                self.ctrl.copy_(q_target)
        self.run_graph("step", self._physics)

    def forward(self) -> None:
        """Recompute poses and velocities after state was written (e.g. after a reset)."""
        self.run_graph("refresh", self._refresh)

    # ------------------------------------------------------------------ masked writes

    @property
    def default_qpos(self) -> torch.Tensor:
        """(nq,) the default stand with the ball parked."""
        return self._default_qpos

    def write_state(self, mask: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Overwrite qpos/qvel of the worlds where ``mask`` (N,) is true; no host sync."""
        m = mask.view(-1, 1)
        self.qpos.copy_(torch.where(m, qpos, self.qpos))
        self.qvel.copy_(torch.where(m, qvel, self.qvel))

    def set_ball_radius(self, mask: torch.Tensor, radius: torch.Tensor) -> None:
        """Per-world ball radius (N,) where ``mask``; mass stays fixed, inertia follows (solid sphere).

        The compiled radius is the largest allowed, so the broadphase bounds stay valid.
        """
        g, b = self.index.ball_geom, self.index.ball_body
        size = self.geom_size[:, g, 0]
        size.copy_(torch.where(mask, radius, size))
        mass = float(self.mj_model.body_mass[b])
        inertia = (0.4 * mass * self.geom_size[:, g, 0] ** 2).unsqueeze(-1).expand(-1, 3)
        self.body_inertia[:, b].copy_(inertia)

    @property
    def ball_radius(self) -> torch.Tensor:
        """(N,) current ball radius per world."""
        return self.geom_size[:, self.index.ball_geom, 0]
