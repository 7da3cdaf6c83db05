"""The dodgeball scene: G1 + actuators + floor + ball + head camera (+ optional gimbal), via MjSpec.

``build_model`` returns the one compiled ``mujoco.MjModel`` that CPU MuJoCo and MuJoCo-Warp both
run; ``SceneIndex`` gives the addresses the rest of the code needs (qpos slices, geom ids). The
numbers come from ``robot.g1`` and ``config.SimCfg``; this module owns only how they are put
together and must not hold simulation state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from pacman_rl.config import SimCfg, ThrowCfg
from pacman_rl.robot import g1

BALL_BODY = "ball"
BALL_GEOM = "ball"
FLOOR_GEOM = "floor"
HEAD_CAMERA = "head_camera"
GIMBAL_JOINT = "gimbal_pitch"
CAMERA_MOUNT_POS = g1.CAMERA_MOUNT_POS
BALL_GROUP = 1
"""Geom group of the ball (the renderer traces this group and one of the robot's, ``env.camera.occluders``)."""
ROBOT_COLLISION_GROUP = 3
ROBOT_VISUAL_GROUP = 2
"""Geom group of the robot's visual meshes (the G1 MJCF's ``visual`` class)."""
OCCLUDER_GROUPS = {"collision": ROBOT_COLLISION_GROUP, "visual": ROBOT_VISUAL_GROUP}
"""The robot's geom group that each ``env.camera.occluders`` traces (beside the ball's)."""
BALL_MAX_RADIUS = 0.125
"""The compiled ball radius: the largest drawn, so the broadphase bounds cover every world's ball."""
SCENE_EXTENT = 3.5
"""``mjStatistic.extent`` of the scene, m (the robot and its parked ball 3 m away). Set, not left to
the compiler, which takes it from every geom's bounds, visual meshes included: MuJoCo-Warp's
renderer starts its rays at the near plane ``vis.map.znear · extent``, so the depth frames would
otherwise move (by float rounding) with the visual meshes."""


class AssetError(FileNotFoundError):
    """A missing or unreadable robot asset (one line naming the file)."""


def camera_frame(pitch_deg: float, roll_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """(3, 3) camera → parent rotation (columns: the camera's x right, y up, z back; MuJoCo's) of a
    camera looking along the parent's +x, pitched up by ``pitch_deg``, then rolled about its
    viewing axis by ``roll_deg`` and turned about the parent's z by ``yaw_deg``."""
    p, r, y = (math.radians(a) for a in (pitch_deg, roll_deg, yaw_deg))
    base = np.array([[0.0, -math.sin(p), -math.cos(p)], [-1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)]])
    roll = np.array([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]])
    yaw = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    return yaw @ base @ roll


def camera_xyaxes(pitch_deg: float, roll_deg: float = 0.0, yaw_deg: float = 0.0) -> tuple[float, ...]:
    """MJCF ``xyaxes`` of ``camera_frame`` (with no roll and yaw: (0, −1, 0, −sin p, 0, cos p))."""
    frame = camera_frame(pitch_deg, roll_deg, yaw_deg)
    return tuple(float(v) for v in (*frame[:, 0], *frame[:, 1]))


def _load_robot_spec(xml: Path) -> mujoco.MjSpec:
    if not xml.is_file():
        raise AssetError(f"robot asset not found: {xml} (the G1 MJCF ships in assets/g1/; see README)")
    try:
        return mujoco.MjSpec.from_file(str(xml))
    except Exception as err:  # mujoco raises ValueError with a multi-line message
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise AssetError(f"cannot load robot asset {xml}: {first}") from None


def build_spec(cfg: SimCfg, gimbal: bool = False, xml: Path = g1.G1_XML) -> mujoco.MjSpec:
    """The scene as an editable ``MjSpec`` (compile it with ``build_model``)."""
    spec = _load_robot_spec(xml)
    spec.modelname = "g1_dodgeball"
    opt = spec.option
    opt.timestep = cfg.timestep
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.iterations = cfg.solver_iterations
    opt.ls_iterations = cfg.ls_iterations
    spec.stat.extent = SCENE_EXTENT

    # Actuated joints: armature, damping and one position servo each, in policy order. With the motor
    # model the damping is its viscous friction Fd; the simulators raise it per substep to
    # g1.motor_command's damping, which adds the Coulomb part.
    damping = g1.FRICTION_VISCOUS if cfg.motor_model else np.zeros(g1.NUM_JOINTS)
    for name, arm, fd, kp, kd, effort in zip(g1.JOINT_NAMES, g1.ARMATURE, damping, g1.KP, g1.KD,
                                             g1.EFFORT_LIMIT):
        joint = spec.joint(name)
        if joint is None:
            raise AssetError(f"robot asset {xml} has no joint {name!r}")
        joint.armature = float(arm)
        joint.damping[0] = float(fd)  # linear coefficient (MuJoCo 4: [linear, polynomial terms])
        act = spec.add_actuator(name=name.removesuffix("_joint"), target=name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[0] = float(kp)
        act.biasprm[:3] = [0.0, -float(kp), -float(kd)]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-float(effort), float(effort)]

    # Collision geoms: feet get friction and priority; other contacts are frictionless.
    for geom in spec.geoms:
        if geom.group != ROBOT_COLLISION_GROUP:
            continue
        is_foot = "_foot" in geom.name
        geom.condim = 3 if is_foot else 1
        geom.priority = 1 if is_foot else 0
        if is_foot:
            geom.friction[0] = 0.6
        if not cfg.self_collision:
            geom.contype = 0

    world = spec.worldbody
    world.add_geom(name=FLOOR_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05],
                   condim=3, group=0, rgba=[0.45, 0.5, 0.55, 1])
    world.add_light(pos=[0, 0, 4], dir=[0, 0, -1], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)

    ball = world.add_body(name=BALL_BODY, pos=list(BALL_PARK))
    ball.add_freejoint(name="ball_joint")
    ball.add_geom(name=BALL_GEOM, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[BALL_MAX_RADIUS, 0, 0],
                  mass=cfg.ball_mass, condim=3, group=BALL_GROUP, rgba=[1.0, 0.45, 0.1, 1])

    torso = spec.body(g1.TORSO_BODY)
    mount = torso
    if gimbal:
        mount = torso.add_body(name="gimbal", pos=list(CAMERA_MOUNT_POS))
        mount.add_joint(name=GIMBAL_JOINT, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, -1, 0],
                        range=[-math.radians(cfg.gimbal_range), math.radians(cfg.gimbal_range)],
                        armature=1e-3, damping=0.0)
        mount.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], mass=0.02,
                       contype=0, conaffinity=0, group=2)
        gain = 1e-3 * (2 * math.pi * 20.0) ** 2
        act = spec.add_actuator(name="gimbal", target=GIMBAL_JOINT)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm[0] = gain
        act.biasprm[:3] = [0.0, -gain, -2 * 1e-3 * 2 * math.pi * 20.0]
    base = np.zeros(3) if gimbal else np.asarray(CAMERA_MOUNT_POS)
    cam = mount.add_camera(name=HEAD_CAMERA, pos=list(base + np.asarray(cfg.camera_offset)), fovy=cfg.camera_fovy)
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = list(camera_xyaxes(cfg.camera_pitch, cfg.camera_roll, cfg.camera_yaw))
    cam.resolution = [16, 9]
    return spec


def build_model(cfg: SimCfg | None = None, gimbal: bool = False, xml: Path = g1.G1_XML) -> mujoco.MjModel:
    """The compiled scene for ``cfg`` (CPU MuJoCo and MuJoCo-Warp run this very model)."""
    spec = build_spec(cfg or SimCfg(), gimbal=gimbal, xml=xml)
    try:
        return spec.compile()
    except Exception as err:
        raise AssetError(f"cannot compile scene from {xml}: {str(err).strip().splitlines()[0]}") from None


@dataclass(frozen=True)
class SceneIndex:
    """Addresses into ``MjModel``/``MjData`` arrays that the environment reads or writes."""

    root_qpos: slice
    """Pelvis free joint: position (3) then quaternion (4, w x y z)."""
    root_qvel: slice
    """Pelvis free joint: linear velocity (world) then angular velocity (body frame)."""
    joint_qpos: np.ndarray
    """(29,) qpos addresses of the actuated joints, policy order."""
    joint_qvel: np.ndarray
    """(29,) qvel addresses of the actuated joints, policy order."""
    ball_qpos: slice
    ball_qvel: slice
    ball_geom: int
    ball_body: int
    floor_geom: int
    root_body: int
    robot_bodies: np.ndarray
    """Body ids of the robot, pelvis first (depth-first order)."""
    robot_geoms: np.ndarray
    """Geom ids of the robot's collision geoms (group 3)."""
    foot_geoms: tuple[np.ndarray, np.ndarray]
    """Collision geom ids of the left and right foot."""
    foot_bodies: np.ndarray
    camera: int
    gimbal_qpos: int | None
    joint_range: np.ndarray
    """(29, 2) joint limits, rad."""
    gimbal_qvel: int | None = None
    """qvel address of the gimbal's pitch joint (None: no gimbal)."""

    @staticmethod
    def from_model(m: mujoco.MjModel) -> SceneIndex:
        def jid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

        def bid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

        def gid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

        joints = [jid(n) for n in g1.JOINT_NAMES]
        root = bid(g1.ROOT_BODY)
        root_j = m.body_jntadr[root]
        ball_b = bid(BALL_BODY)
        ball_j = m.body_jntadr[ball_b]
        robot_bodies = np.array([b for b in range(m.nbody) if m.body_rootid[b] == root])
        robot_geoms = np.array([g for g in range(m.ngeom)
                                if m.geom_group[g] == ROBOT_COLLISION_GROUP and m.geom_bodyid[g] in robot_bodies])
        feet = tuple(np.array([g for g in robot_geoms if m.geom_bodyid[g] == bid(b)]) for b in g1.FOOT_BODIES)
        gimbal_j = jid(GIMBAL_JOINT)
        return SceneIndex(
            root_qpos=slice(int(m.jnt_qposadr[root_j]), int(m.jnt_qposadr[root_j]) + 7),
            root_qvel=slice(int(m.jnt_dofadr[root_j]), int(m.jnt_dofadr[root_j]) + 6),
            joint_qpos=np.array([m.jnt_qposadr[j] for j in joints]),
            joint_qvel=np.array([m.jnt_dofadr[j] for j in joints]),
            ball_qpos=slice(int(m.jnt_qposadr[ball_j]), int(m.jnt_qposadr[ball_j]) + 7),
            ball_qvel=slice(int(m.jnt_dofadr[ball_j]), int(m.jnt_dofadr[ball_j]) + 6),
            ball_geom=gid(BALL_GEOM),
            ball_body=ball_b,
            floor_geom=gid(FLOOR_GEOM),
            root_body=root,
            robot_bodies=robot_bodies,
            robot_geoms=robot_geoms,
            foot_geoms=feet,
            foot_bodies=np.array([bid(b) for b in g1.FOOT_BODIES]),
            camera=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, HEAD_CAMERA),
            gimbal_qpos=int(m.jnt_qposadr[gimbal_j]) if gimbal_j >= 0 else None,
            joint_range=np.array([m.jnt_range[j] for j in joints]),
            gimbal_qvel=int(m.jnt_dofadr[gimbal_j]) if gimbal_j >= 0 else None,
        )


def default_qpos(m: mujoco.MjModel, index: SceneIndex | None = None) -> np.ndarray:
    """qpos of the default stand: pelvis at 0.76 m, knees bent, ball parked out of play."""
    index = index or SceneIndex.from_model(m)
    qpos = m.qpos0.copy()
    qpos[index.root_qpos] = [0.0, 0.0, g1.DEFAULT_BASE_HEIGHT, 1.0, 0.0, 0.0, 0.0]
    qpos[index.joint_qpos] = g1.DEFAULT_JOINT_POS
    qpos[index.ball_qpos] = [*BALL_PARK, 1.0, 0.0, 0.0, 0.0]
    return qpos


_PARK = ThrowCfg().park_offset
BALL_PARK = (_PARK[0], _PARK[1], max(_PARK[2], BALL_MAX_RADIUS))
"""Where a ball out of play rests for a robot spawned at the origin: ``ThrowCfg.park_offset``,
lying on the floor (the environment parks each world's ball by its own home and radius)."""
