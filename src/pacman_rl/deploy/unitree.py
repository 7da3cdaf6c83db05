"""The Unitree G1 hardware backend: joint targets → ``unitree_hg`` ``LowCmd_``; ``LowState_`` → state.

Owns the packing of a 29-joint position command into the low-level command layout, its validation
(joint count, finite values, gains within the actuator table, targets within the model's joint
limits), its CRC, and the DDS wiring through ``unitree_sdk2py``. ``dry_run=True`` (the default)
packs and validates every command exactly as the real path does and sends nothing, so the whole
deploy loop can be exercised on a laptop; the SDK is imported only when ``dry_run=False`` and its
absence is one line. This module knows nothing of policies or observations.

The G1's motor index i (0–28) is the policy's joint i (``robot.g1.JOINT_NAMES``: legs, waist,
arms — the SDK's ``G1JointIndex`` order); ``LowCmd_`` carries 35 motor slots and the 6 beyond the
29 are sent disabled. In ``mode_pr = 0`` (pitch/roll) the firmware maps ankle pitch/roll to the
parallel linkage, matching the model's ankle joints.

Before the real backend can command the robot, the robot's own locomotion service must be released
(hang the robot, then the remote's debug mode, or ``MotionSwitcherClient().ReleaseMode()`` as in
Unitree's ``g1_low_level_example.py``). On some G1s the waist roll/pitch are mechanically locked;
the policy's targets for them are then ignored by the robot.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field

import numpy as np

from pacman_rl.deploy.backend import (
    BALL_STATE,
    DEPTH_CAMERA,
    ROBOT_STATE,
    SIMULATED,
    BallState,
    RobotBackend,
    RobotState,
)
from pacman_rl.robot import g1

NUM_MOTORS = g1.NUM_JOINTS
"""Motors the G1 (29 DoF) drives, = policy joints."""
HG_MOTOR_SLOTS = 35
"""``motor_cmd`` entries of a ``unitree_hg`` ``LowCmd_``."""
MOTOR_ENABLE, MOTOR_DISABLE = 1, 0
"""``MotorCmd_.mode`` values."""
MODE_PR = 0
"""``LowCmd_.mode_pr``: 0 = pitch/roll ankle control (the model's ankle joints), 1 = A/B motors."""
LOWCMD_TOPIC, LOWSTATE_TOPIC = "rt/lowcmd", "rt/lowstate"

HG_LOWCMD_FORMAT = "<2B2x" + "B3x5fI" * HG_MOTOR_SLOTS + "5I"
"""Little-endian, 4-byte aligned image of ``unitree_hg::msg::dds_::LowCmd_``: mode_pr, mode_machine,
then 35 × (mode, q, dq, tau, kp, kd, reserve), then reserve[4] and crc — 1004 bytes. It follows the
packing in ``unitree_sdk2py/utils/crc.py`` (``__packFmtHGLowCmd``)."""


SDK_SOURCE = "github.com/unitreerobotics/unitree_sdk2_python"
"""Where to install ``unitree_sdk2py`` from."""


class SDKMissingError(ImportError):
    """The real G1 backend was requested but ``unitree_sdk2py`` is not importable (``missing``: the
    module that failed)."""

    def __init__(self, missing: str):
        self.missing = missing
        super().__init__(f"the real G1 backend needs unitree_sdk2py ({missing} not importable): install it from "
                         f"{SDK_SOURCE}, or use G1LowLevel(meta, dry_run=True)")


class CommandError(ValueError):
    """A low-level command failed validation (one line: which joint, which value, which bound)."""


# ---------------------------------------------------------------------------------------------- CRC

def _crc32_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ 0x04C11DB7) if crc & 0x80000000 else (crc << 1)
        table.append(crc & 0xFFFFFFFF)
    return tuple(table)


_CRC_TABLE = _crc32_table()


def crc32_mpeg2(data: bytes, crc: int = 0xFFFFFFFF) -> int:
    """CRC-32/MPEG-2: polynomial 0x04C11DB7, init 0xFFFFFFFF, MSB first, no reflection, no final
    xor (check value of b"123456789": 0x0376E6E7)."""
    for b in data:
        crc = ((crc << 8) & 0xFFFFFFFF) ^ _CRC_TABLE[((crc >> 24) ^ b) & 0xFF]
    return crc


def unitree_crc32(packed: bytes) -> int:
    """The CRC of a packed Unitree message, computed as Unitree's ``crc32_core`` does.

    Unitree reads the packed message (``HG_LOWCMD_FORMAT``) as little-endian uint32 words, drops the
    last word (the crc field itself) and runs, per word and MSB first, ``crc = crc << 1 ^ (poly if
    the top bit was set) ^ (poly if the data bit is set)`` from 0xFFFFFFFF with poly 0x04C11DB7.
    Those two xors fold into one (``top ^ bit``), which is CRC-32/MPEG-2 fed each word's big-endian
    bytes — what this computes, table-driven. The layout and the loop are reproduced from
    unitree_sdk2_python's ``utils/crc.py`` as published, not checked here against an installed SDK:
    treat dry-run CRCs as a documented CRC-32 over ``HG_LOWCMD_FORMAT`` until compared once with
    ``CRC().Crc(msg)`` on the robot's computer. A mismatch cannot corrupt a real command: on the
    robot, ``G1LowLevel`` sets the sent message's crc with the SDK's own ``CRC().Crc(msg)``.
    """
    n = len(packed) // 4 - 1
    words = struct.unpack(f"<{n}I", packed[: 4 * n])
    return crc32_mpeg2(struct.pack(f">{n}I", *words))


# ---------------------------------------------------------------------------------------- command

@dataclass
class MotorCmd:
    """One ``MotorCmd_`` of ``unitree_hg``: mode, q (rad), dq (rad/s), tau (N·m), kp, kd, reserve."""

    mode: int = MOTOR_DISABLE
    q: float = 0.0
    dq: float = 0.0
    tau: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    reserve: int = 0


@dataclass
class LowCmd:
    """Plain-Python mirror of ``unitree_hg::msg::dds_::LowCmd_`` (field for field)."""

    mode_pr: int = MODE_PR
    mode_machine: int = 0
    motor_cmd: list[MotorCmd] = field(default_factory=lambda: [MotorCmd() for _ in range(HG_MOTOR_SLOTS)])
    reserve: list[int] = field(default_factory=lambda: [0, 0, 0, 0])
    crc: int = 0

    def pack(self) -> bytes:
        """The 1004-byte little-endian image (``HG_LOWCMD_FORMAT``), crc field included."""
        values: list = [self.mode_pr, self.mode_machine]
        for m in self.motor_cmd:
            values += [m.mode, m.q, m.dq, m.tau, m.kp, m.kd, m.reserve]
        values += [*self.reserve, self.crc]
        return struct.pack(HG_LOWCMD_FORMAT, *values)

    def compute_crc(self) -> int:
        return unitree_crc32(self.pack())


def default_joint_range() -> np.ndarray:
    """(29, 2) joint limits, rad, of the project's G1 model (``sim.scene``)."""
    from pacman_rl.sim.scene import SceneIndex, build_model

    return SceneIndex.from_model(build_model()).joint_range


def _import_sdk():
    try:
        from unitree_sdk2py.core.channel import ChannelFactoryInitialize, ChannelPublisher, ChannelSubscriber
        from unitree_sdk2py.idl.default import unitree_hg_msg_dds__LowCmd_
        from unitree_sdk2py.idl.unitree_hg.msg.dds_ import LowCmd_, LowState_
        from unitree_sdk2py.utils.crc import CRC
    except ImportError as err:
        raise SDKMissingError(err.name or str(err)) from None
    return dict(init=ChannelFactoryInitialize, Publisher=ChannelPublisher, Subscriber=ChannelSubscriber,
                new_cmd=unitree_hg_msg_dds__LowCmd_, LowCmd_=LowCmd_, LowState_=LowState_, CRC=CRC)


class G1LowLevel(RobotBackend):
    """The G1 as a ``RobotBackend``: position targets with the policy's gains, 29 motors.

    ``meta`` is the ``policy.json`` dict (``joint_names``, ``kp``, ``kd``). Every command is built
    by ``build_command`` and checked by ``validate`` before it is sent (or, in dry run, recorded
    in ``last_command``/``sent``); a failed check raises ``CommandError`` and nothing is sent.
    Targets outside the joint limits are rejected, not clipped — clip in the deploy loop
    (``np.clip(q, *joint_range.T)``) if the policy is allowed to ask past a limit.
    """

    name = "the G1"

    def __init__(self, meta: dict, dry_run: bool = True, network_interface: str | None = None,
                 joint_range: np.ndarray | None = None, gain_factor: float = 1.0, domain_id: int = 0,
                 state_timeout: float = 1.0, camera=None, ball_source=None, sim: RobotBackend | None = None):
        """
        dry_run: pack and validate without the SDK and without sending.
        camera: a callable giving (depth (H, W) m, ball mask (H, W) bool[, capture time on this
            backend's clock, s]) in the trained camera's field of view — the head camera with its ball
            tracker (``deploy.realsense.HeadCamera``: a D435i or a recording of one, reprojected into
            the trained camera), or a simulated stream; gives the ``depth_camera`` capability.
        ball_source: a callable giving a ``BallState`` (an external ball tracker): ``ball_state``.
        sim: dry run only — a simulated robot standing in for the hardware: its state is read, and
            every packed and validated command's targets are applied to it.
        network_interface: the robot's ethernet interface for DDS (e.g. "eth0"; None: SDK default).
        joint_range: (29, 2) limits, rad; None reads them from the project's G1 model.
        gain_factor: kp/kd may be at most this multiple of the actuator table's value (≥ 0 always).
        domain_id: DDS domain (0 on the robot's network).
        state_timeout: real backend: ``read_state`` waits at most this long for the first LowState_, s.
        """
        names = tuple(meta.get("joint_names", ()))
        if names != g1.JOINT_NAMES:
            raise ValueError(f"policy joint_names ({len(names)}) differ from the G1 motor order "
                             f"({NUM_MOTORS}, robot.g1.JOINT_NAMES)")
        self.kp = np.asarray(meta["kp"], dtype=np.float64)
        self.kd = np.asarray(meta["kd"], dtype=np.float64)
        self.joint_range = np.asarray(default_joint_range() if joint_range is None else joint_range, dtype=np.float64)
        if self.joint_range.shape != (NUM_MOTORS, 2):
            raise ValueError(f"joint_range shape {self.joint_range.shape}, expected ({NUM_MOTORS}, 2)")
        self.target_limits = self.joint_range
        self.kp_max = gain_factor * g1.KP
        self.kd_max = gain_factor * g1.KD
        self.dry_run = dry_run
        self.mode_machine = 0
        self.last_command: LowCmd | None = None
        self.sent: list[LowCmd] = []
        """Dry run: every command 'sent', in order (kept to the last 1000)."""
        self._closed = False
        self._state_timeout = state_timeout
        self._low_state = None
        self._sdk = None
        self._check_gains(self.kp, self.kd)
        if sim is not None and not dry_run:
            raise ValueError("G1LowLevel: sim= stands in for the robot in a dry run only")
        self._camera, self._ball_source, self.sim = camera, ball_source, sim
        self.capabilities = frozenset({ROBOT_STATE} | ({DEPTH_CAMERA} if camera is not None else set())
                                      | ({BALL_STATE} if ball_source is not None else set())
                                      | ({SIMULATED} if sim is not None else set()))
        if not dry_run:
            self._sdk = _import_sdk()
            if network_interface is None:
                self._sdk["init"](domain_id)
            else:
                self._sdk["init"](domain_id, network_interface)
            self._pub = self._sdk["Publisher"](LOWCMD_TOPIC, self._sdk["LowCmd_"])
            self._pub.Init()
            self._sub = self._sdk["Subscriber"](LOWSTATE_TOPIC, self._sdk["LowState_"])
            self._sub.Init(self._on_state, 10)
            self._crc = self._sdk["CRC"]()

    # ------------------------------------------------------------------ validation

    def _check_gains(self, kp: np.ndarray, kd: np.ndarray) -> None:
        for name, gains, top in (("kp", kp, self.kp_max), ("kd", kd, self.kd_max)):
            if gains.shape != (NUM_MOTORS,):
                raise CommandError(f"{name}: {gains.shape[0] if gains.ndim == 1 else gains.shape} values, "
                                   f"expected {NUM_MOTORS}")
            bad = np.flatnonzero(~np.isfinite(gains) | (gains < 0) | (gains > top * (1 + 1e-6)))
            if bad.size:
                i = int(bad[0])
                raise CommandError(f"{name} of {g1.JOINT_NAMES[i]} is {gains[i]:.4g}, allowed [0, {top[i]:.4g}] "
                                   "(actuator table × gain_factor)")

    def _check_targets(self, q: np.ndarray) -> None:
        if q.shape != (NUM_MOTORS,):
            raise CommandError(f"q_target: {q.shape[0] if q.ndim == 1 else q.shape} values, expected {NUM_MOTORS}")
        bad = np.flatnonzero(~np.isfinite(q))
        if bad.size:
            i = int(bad[0])
            raise CommandError(f"q_target of {g1.JOINT_NAMES[i]} is {q[i]} (not finite)")
        lo, hi = self.joint_range[:, 0], self.joint_range[:, 1]
        tol = 1e-6  # the wire format is float32: a target clipped to a limit may round past it by ~1e-7
        bad = np.flatnonzero((q < lo - tol) | (q > hi + tol))
        if bad.size:
            i = int(bad[0])
            raise CommandError(f"q_target of {g1.JOINT_NAMES[i]} is {q[i]:.4f} rad, outside its limits "
                               f"[{lo[i]:.4f}, {hi[i]:.4f}]")

    def validate(self, cmd: LowCmd) -> None:
        """Check a packed command: 35 slots, 29 enabled position servos with finite in-limit targets,
        dq = tau = 0, gains within the table, the rest disabled and zero, and a matching CRC."""
        if len(cmd.motor_cmd) != HG_MOTOR_SLOTS:
            raise CommandError(f"LowCmd has {len(cmd.motor_cmd)} motor slots, expected {HG_MOTOR_SLOTS}")
        active, spare = cmd.motor_cmd[:NUM_MOTORS], cmd.motor_cmd[NUM_MOTORS:]
        if any(m.mode != MOTOR_ENABLE for m in active):
            raise CommandError(f"LowCmd: motors 0–{NUM_MOTORS - 1} must all be enabled (mode {MOTOR_ENABLE})")
        if any(m.mode != MOTOR_DISABLE or m.kp or m.kd or m.q or m.tau for m in spare):
            raise CommandError(f"LowCmd: slots {NUM_MOTORS}–{HG_MOTOR_SLOTS - 1} must be disabled and zero")
        if any(m.dq != 0.0 or m.tau != 0.0 for m in active):
            raise CommandError("LowCmd: dq and tau must be 0 for position control")
        self._check_targets(np.array([m.q for m in active]))
        self._check_gains(np.array([m.kp for m in active]), np.array([m.kd for m in active]))
        if cmd.crc != cmd.compute_crc():
            raise CommandError(f"LowCmd crc {cmd.crc:#010x} ≠ computed {cmd.compute_crc():#010x}")

    def build_command(self, q_target, kp: np.ndarray | None = None, kd: np.ndarray | None = None) -> LowCmd:
        """A validated ``LowCmd`` for absolute targets ``q_target`` (29,), rad: mode enabled, dq = 0,
        tau = 0, the policy's kp/kd (or the given ones), float32 values, CRC set."""
        if hasattr(q_target, "detach"):
            q_target = q_target.detach().cpu().numpy()
        q = np.asarray(q_target, dtype=np.float64)
        self._check_targets(q)
        kp = self.kp if kp is None else np.asarray(kp, dtype=np.float64)
        kd = self.kd if kd is None else np.asarray(kd, dtype=np.float64)
        self._check_gains(kp, kd)
        cmd = LowCmd(mode_pr=MODE_PR, mode_machine=self.mode_machine)
        f32 = lambda x: float(np.float32(x))  # noqa: E731 — the wire format is float32
        for i in range(NUM_MOTORS):
            cmd.motor_cmd[i] = MotorCmd(MOTOR_ENABLE, f32(q[i]), 0.0, 0.0, f32(kp[i]), f32(kd[i]))
        cmd.crc = cmd.compute_crc()
        self.validate(cmd)
        return cmd

    # ------------------------------------------------------------------ RobotBackend

    def _on_state(self, msg) -> None:
        self._low_state = msg

    def send_targets(self, q_target) -> None:
        if self._closed:
            raise RuntimeError("G1LowLevel: send_targets after close()")
        self._send(self.build_command(q_target))

    def _send(self, cmd: LowCmd) -> None:
        self.last_command = cmd
        if self.dry_run:
            self.sent.append(cmd)
            del self.sent[:-1000]
            if self.sim is not None:
                self.sim.send_targets(np.array([m.q for m in cmd.motor_cmd[:NUM_MOTORS]], dtype=np.float64))
            return
        if self._low_state is None:
            raise RuntimeError("G1LowLevel: no LowState_ received yet; call read_state() before send_targets()")
        msg = self._sdk["new_cmd"]()
        msg.mode_pr, msg.mode_machine = cmd.mode_pr, int(self._low_state.mode_machine)
        for i, m in enumerate(cmd.motor_cmd):
            out = msg.motor_cmd[i]
            out.mode, out.q, out.dq, out.tau, out.kp, out.kd = m.mode, m.q, m.dq, m.tau, m.kp, m.kd
        msg.crc = self._crc.Crc(msg)
        self._pub.Write(msg)

    def read_state(self) -> RobotState:
        """Real: the latest ``LowState_`` (waits up to ``state_timeout`` for the first one). Dry run:
        the last commanded targets at rest, upright (the default pose before any command)."""
        if self.dry_run and self.sim is not None:
            return self.sim.read_state()
        if self.dry_run:
            q = (np.array([m.q for m in self.last_command.motor_cmd[:NUM_MOTORS]])
                 if self.last_command is not None else g1.DEFAULT_JOINT_POS.copy())
            return RobotState(q=q, dq=np.zeros(NUM_MOTORS), quat=np.array([1.0, 0.0, 0.0, 0.0]),
                              gyro=np.zeros(3), stamp=time.monotonic())
        deadline = time.monotonic() + self._state_timeout
        while self._low_state is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {LOWSTATE_TOPIC} from the G1 within {self._state_timeout} s "
                                   "(network interface? robot in debug mode?)")
            time.sleep(0.002)
        s = self._low_state
        self.mode_machine = int(s.mode_machine)  # commands must echo the robot's mode_machine
        motors = s.motor_state[:NUM_MOTORS]
        return RobotState(q=np.array([m.q for m in motors]), dq=np.array([m.dq for m in motors]),
                          quat=np.array(s.imu_state.quaternion, dtype=np.float64),
                          gyro=np.array(s.imu_state.gyroscope, dtype=np.float64), stamp=time.monotonic(),
                          tau_est=np.array([m.tau_est for m in motors]))

    def camera(self):
        if self._camera is None:
            return super().camera()
        return self._camera()

    def ball_state(self) -> BallState:
        if self._ball_source is None:
            return super().ball_state()
        return self._ball_source()

    def events(self) -> dict[str, bool]:
        return self.sim.events() if self.sim is not None else super().events()

    def throw(self, throws, k: int = 0) -> None:
        if self.sim is None:
            super().throw(throws, k)
        self.sim.throw(throws, k)

    def damping_command(self) -> LowCmd:
        """Every motor enabled with kp = 0 and the table's kd: the robot goes limp but slowly."""
        cmd = LowCmd(mode_pr=MODE_PR, mode_machine=self.mode_machine)
        for i in range(NUM_MOTORS):
            cmd.motor_cmd[i] = MotorCmd(MOTOR_ENABLE, 0.0, 0.0, 0.0, 0.0, float(np.float32(g1.KD[i])))
        cmd.crc = cmd.compute_crc()
        return cmd

    def close(self) -> None:
        """Send one damping command and stop (idempotent)."""
        if self._closed:
            return
        self._closed = True
        close_camera = getattr(self._camera, "close", None)  # a real camera: stop it, finish its recording
        if callable(close_camera):
            close_camera()
        if self.dry_run and self.sim is not None:  # the stand-in robot is not put limp
            self.sim.close()
            return
        if self.dry_run or self._low_state is not None:
            self._send(self.damping_command())
        if not self.dry_run:
            for channel in (self._sub, self._pub):
                close = getattr(channel, "Close", None)
                if callable(close):
                    close()


__all__ = ["G1LowLevel", "LowCmd", "MotorCmd", "CommandError", "SDKMissingError", "unitree_crc32",
           "crc32_mpeg2", "HG_LOWCMD_FORMAT", "NUM_MOTORS", "HG_MOTOR_SLOTS", "default_joint_range"]
