"""Left/right mirroring (rl/symmetry.py): the joint table from the MJCF, involution, the physics
check (the env's observation of the mirrored world = the mirrored observation), a symmetrised
policy, and rsl-rl's data-augmentation contract."""

from __future__ import annotations

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
import torch
from conftest import cpu_config
from tensordict import TensorDict

from pacman_rl.contract import actor_layout
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.rl.symmetry import (
    data_augmentation,
    joint_mirror,
    mirror_actions,
    mirror_amp_features,
    mirror_observations,
    symmetry_tables,
)
from pacman_rl.robot import g1
from pacman_rl.sim.scene import SceneIndex, build_model

MODES = ("state", "fixed_camera", "gimbal", "none")
FLIPPED = {"hip_roll", "hip_yaw", "ankle_roll", "waist_yaw", "waist_roll", "shoulder_roll", "shoulder_yaw",
           "wrist_roll", "wrist_yaw"}
"""Joints whose angle changes sign under the mirror (roll and yaw axes); pitch, knee, elbow keep it."""
M = torch.tensor([1.0, -1.0, 1.0])


class _StubEnv:
    """What the mirror tables read of an env (config, layout, model, index), without a simulator."""

    def __init__(self, perception: str):
        model = build_model(gimbal=perception == "gimbal")
        self.cfg = cpu_config(2, f"env.perception={perception}")
        self.layout = actor_layout(self.cfg.env.history, perception, self.cfg.env.camera.frame_offsets)
        self.sim = SimpleNamespace(mj_model=model, index=SceneIndex.from_model(model))


@pytest.fixture(scope="module")
def stub_envs():
    return {mode: _StubEnv(mode) for mode in MODES}


# ---------------------------------------------------------------------------- the joint table

def test_joint_signs_follow_the_mjcf_axes():
    perm, sign = joint_mirror(build_model())
    for i, name in enumerate(g1.JOINT_NAMES):
        assert g1.JOINT_NAMES[perm[i]] == g1.mirror_name(name)
        suffix = name.removesuffix("_joint").removeprefix("left_").removeprefix("right_")
        assert sign[i] == (-1.0 if suffix in FLIPPED else 1.0), name
    assert g1.mirror_name("waist_yaw_joint") == "waist_yaw_joint" and g1.mirror_name("left_x") == "right_x"
    # a joint's axis turned the wrong way is caught, not silently signed
    spec = mujoco.MjSpec.from_file(str(g1.G1_XML))
    spec.joint("right_knee_joint").axis = [1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="left_knee_joint"):
        joint_mirror(spec.compile())


def test_default_pose_limits_and_gains_are_mirror_consistent():
    perm, sign = joint_mirror(build_model())
    assert np.array_equal(sign * g1.DEFAULT_JOINT_POS[perm], g1.DEFAULT_JOINT_POS)
    lo, hi = SceneIndex.from_model(build_model()).joint_range.T
    mirrored = np.sort(np.stack([sign * lo[perm], sign * hi[perm]]), axis=0)  # a flipped joint swaps its ends
    assert np.abs(mirrored - np.stack([lo, hi])).max() < 1e-6
    for table in (g1.ACTION_SCALE, g1.KP, g1.KD, g1.EFFORT_LIMIT, g1.TORQUE_WITH, g1.TORQUE_AGAINST,
                  g1.FRICTION_STATIC, g1.FRICTION_VISCOUS, g1.ARMATURE):
        assert np.array_equal(table[perm], table)
    a = torch.randn(5, g1.NUM_JOINTS, generator=torch.Generator().manual_seed(0))
    q_target = torch.tensor(g1.DEFAULT_JOINT_POS) + torch.tensor(g1.ACTION_SCALE) * a.double()
    mirrored_target = torch.tensor(sign) * q_target[:, perm]  # the mirror of the target the env commands
    assert torch.allclose(torch.tensor(g1.DEFAULT_JOINT_POS)
                          + torch.tensor(g1.ACTION_SCALE) * mirror_actions(a).double(), mirrored_target)


def test_mirrored_pose_mirrors_every_body():
    """Kinematics (CPU MuJoCo): in the mirrored configuration every body sits at the mirror image of
    its counterpart with orientation M R M — the frame convention the critic's link terms rely on."""
    model = build_model(gimbal=True)
    ix = SceneIndex.from_model(model)
    perm, sign = joint_mirror(model)
    rng = np.random.default_rng(0)
    a, b = mujoco.MjData(model), mujoco.MjData(model)
    worst_pos = worst_rot = 0.0
    for _ in range(5):
        lo, hi = ix.joint_range.T
        q = rng.uniform(lo, hi)
        a.qpos[ix.joint_qpos] = q
        quat = rng.normal(size=4)
        a.qpos[ix.root_qpos] = [*rng.normal(size=3), *(quat / np.linalg.norm(quat))]
        a.qpos[ix.gimbal_qpos] = rng.uniform(-0.5, 0.5)
        b.qpos[:] = a.qpos
        b.qpos[ix.joint_qpos] = sign * q[perm]
        b.qpos[ix.root_qpos] = a.qpos[ix.root_qpos] * [1, -1, 1, 1, -1, 1, -1]
        mujoco.mj_kinematics(model, a)
        mujoco.mj_kinematics(model, b)
        bodies = ix.robot_bodies
        cp = bodies[[list(bodies).index(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY,
                                                          g1.mirror_name(model.body(k).name))) for k in bodies]]
        m = np.diag([1.0, -1.0, 1.0])
        worst_pos = max(worst_pos, np.abs(b.xpos[bodies] - a.xpos[cp] @ m).max())
        rot_a = a.xmat[cp].reshape(-1, 3, 3)
        worst_rot = max(worst_rot, np.abs(b.xmat[bodies].reshape(-1, 3, 3) - m @ rot_a @ m).max())
    print(f"mirrored pose: body positions within {worst_pos:.1e} m, rotations within {worst_rot:.1e}")
    assert worst_pos < 1e-4 and worst_rot < 1e-4  # the MJCF's own asymmetry is ~1e-5 m


# ---------------------------------------------------------------------------- involution

def _random_obs(env, gen, batch=6) -> TensorDict:
    groups = {name: table.dim for name, table in symmetry_tables(env).groups.items()}
    return TensorDict({k: torch.randn(batch, d, generator=gen) for k, d in groups.items()}, batch_size=[batch])


@pytest.mark.parametrize("mode", MODES)
def test_mirror_twice_is_the_identity(stub_envs, mode):
    env, gen = stub_envs[mode], torch.Generator().manual_seed(1)
    obs = _random_obs(env, gen)
    once = mirror_observations(env, obs)
    twice = mirror_observations(env, once)
    for key in obs.keys():
        assert torch.equal(twice[key], obs[key]), key
        assert not torch.equal(once[key], obs[key]), key  # and not the identity itself
    a = torch.randn(6, g1.NUM_JOINTS, generator=gen)
    assert torch.equal(mirror_actions(mirror_actions(a)), a) and not torch.equal(mirror_actions(a), a)
    f = torch.randn(6, 2 * symmetry_tables(env).groups["amp"].dim, generator=gen)  # (s, s′) pairs
    assert torch.equal(mirror_amp_features(mirror_amp_features(f)), f)


def test_mirror_reads_the_layout_term_by_term(stub_envs):
    """Spot checks against the contract's layout: history frames stay in place, each term mirrors
    by its own rule, the depth frames' columns reverse."""
    env = stub_envs["gimbal"]
    lay = env.layout
    x = torch.arange(max(s.stop for s in lay.values()), dtype=torch.float32).unsqueeze(0) + 1
    y = mirror_observations(env, TensorDict({"actor": x}, batch_size=[1]))["actor"][0]
    x = x[0]

    def term(v, name):
        s = lay[name]
        return v[s.start : s.stop].reshape(s.frames, s.dim)

    assert torch.equal(term(y, "base_ang_vel"), term(x, "base_ang_vel") * -M)
    assert torch.equal(term(y, "projected_gravity"), term(x, "projected_gravity") * M)
    assert torch.equal(term(y, "command"), term(x, "command") * torch.tensor([1.0, -1.0, -1.0]))
    assert torch.equal(term(y, "gimbal_angle"), term(x, "gimbal_angle"))
    perm, sign = joint_mirror(env.sim.mj_model)
    for name in ("joint_pos", "joint_vel", "last_action"):
        assert torch.equal(term(y, name), term(x, name)[:, perm] * torch.tensor(sign, dtype=torch.float32))
    depth = term(y, "depth").reshape(-1, 9, 16)
    assert torch.equal(depth, term(x, "depth").reshape(-1, 9, 16).flip(-1))


def test_unknown_group_or_width_raises(stub_envs):
    env = stub_envs["state"]
    obs = _random_obs(env, torch.Generator().manual_seed(0))
    obs["height_scan"] = torch.zeros(6, 10)
    with pytest.raises(KeyError, match="height_scan"):
        mirror_observations(env, obs)
    with pytest.raises(ValueError, match="actor"):
        mirror_observations(env, TensorDict({"actor": torch.zeros(6, 7)}, batch_size=[6]))


# ---------------------------------------------------------------------------- the physics

def _mirror_world(env, qpos: torch.Tensor, qvel: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """qpos/qvel of the world reflected across the plane y = 0: both free bodies (pelvis, ball)
    position y → −y, quaternion (w, x, y, z) → (w, −x, y, −z), world linear velocity y → −y,
    body-frame angular velocity (−ωx, ωy, −ωz); the joints by the joint mirror; the gimbal as is."""
    ix = env.sim.index
    perm, sign = joint_mirror(env.sim.mj_model)
    sign = torch.tensor(sign, dtype=qpos.dtype)
    q, v = qpos.clone(), qvel.clone()
    for fq, fv in ((ix.root_qpos, ix.root_qvel), (ix.ball_qpos, ix.ball_qvel)):
        q[:, fq] = qpos[:, fq] * torch.tensor([1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0])
        v[:, fv] = qvel[:, fv] * torch.tensor([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    jq, jv = torch.as_tensor(ix.joint_qpos), torch.as_tensor(ix.joint_qvel)
    q[:, jq] = qpos[:, jq[perm]] * sign
    v[:, jv] = qvel[:, jv[perm]] * sign
    return q, v


def _shadow(a: DodgeEnv, b: DodgeEnv, reset: torch.Tensor) -> TensorDict:
    """Put ``b`` in the mirror image of ``a``'s current state and build its observations the way a
    step ends (``reset`` worlds refill their histories); b's history and depth stack thus hold the
    mirrored frames of a's."""
    every = torch.ones(a.num_envs, dtype=torch.bool)
    qpos, qvel = _mirror_world(a, a.sim.qpos, a.sim.qvel)
    b.sim.write_state(every, qpos, qvel)
    b.sim.set_ball_radius(every, a.sim.ball_radius.clone())
    perm, sign = joint_mirror(a.sim.mj_model)  # checked against the roll/yaw rule above
    b.actions.copy_(a.actions[:, perm] * torch.tensor(sign, dtype=torch.float32))
    b.commands.copy_(a.commands * torch.tensor([1.0, -1.0, -1.0]))  # (vx, vy, ωz) → (vx, −vy, −ωz)
    b.launcher.in_flight.copy_(a.launcher.in_flight)
    b.sim.forward()
    b.perception.update(reset, b.launcher.in_flight)
    b._obs = b.observations.build(b._state(), reset)
    return b._obs


@pytest.mark.parametrize("mode", ["state", "fixed_camera", "gimbal", "none"])
def test_observation_of_the_mirrored_world_is_the_mirrored_observation(mode):
    """Env a plays random actions against a thrown ball; after every step env b is put in the
    mirror image of a's world (``_shadow``). b's observation of its world must equal the mirror of
    a's observation: every group (actor with its full history and depth stack, privileged, teacher,
    AMP), up to float32 kinematics, the MJCF's ~1e-5 m asymmetry and, for depth, render precision."""
    cfg = cpu_config(2, f"env.perception={mode}", "env.camera.randomize=false", "env.home.fraction=0",
                     "env.throws.standing_fraction=0")
    a, b = DodgeEnv(cfg, amp_features=True), DodgeEnv(cfg, amp_features=True)
    a.terminate_on_hit = False
    for env in (a, b):
        env.observations.teacher = True
    gen = torch.Generator().manual_seed(0)
    every = torch.ones(2, dtype=torch.bool)
    a.commands.copy_(torch.randn(2, 3, generator=gen))
    a._obs = a.observations.build(a._state(), every)
    obs_b = _shadow(a, b, every)
    throws = seeded_throws(2, seed=3)
    throws.launch_pos[:] = torch.tensor([[2.5, 0.6, 1.3], [2.2, -0.4, 1.6]])
    throws.aim[:] = torch.tensor([[0.0, 0.1, 1.1], [0.2, 0.0, 1.0]])
    throws.flight_time[:] = 0.6
    throws.up[:] = True
    errors: dict[str, float] = {}
    depth_errors, depth_pixels, visible = [], 0, 0
    for step in range(24):
        if step == 2:
            a.launch(every, throws)
        a.commands.copy_(torch.randn(2, 3, generator=gen))
        obs_a, _, done, _ = a.step(0.3 * torch.randn(2, a.num_actions, generator=gen))
        obs_b = _shadow(a, b, done)
        cam = a.sim.index.camera  # the renderer's camera pose follows the written state
        assert torch.allclose(b.sim.cam_xpos[:, cam], a.sim.cam_xpos[:, cam] * M, atol=1e-4)
        expect = mirror_observations(a, obs_a)
        assert set(obs_b.keys()) == {"actor", "privileged", "teacher", "amp"}
        for key in obs_b.keys():
            diff = (obs_b[key] - expect[key]).abs()
            if mode in ("fixed_camera", "gimbal") and key == "actor":
                s = a.layout["depth"]
                depth = diff[:, s.start : s.stop]
                depth_errors.append(depth.max().item())
                depth_pixels += int((depth > 1e-3).sum())
                diff = torch.cat([diff[:, : s.start], diff[:, s.stop :]], dim=-1)
            errors[key] = max(errors.get(key, 0.0), diff.max().item())
        visible += int(a.perception.visible.sum())
        assert a.launcher.in_flight.all() or step < 2
    print(f"{mode}: max |obs(mirrored world) − mirror(obs)| " + ", ".join(f"{k} {v:.1e}" for k, v in errors.items())
          + (f"; depth max {max(depth_errors):.1e}, {depth_pixels} entries > 1e-3, ball seen in {visible} frames"
             if depth_errors else ""))
    for key, err in errors.items():  # measured: actor and teacher exact, privileged and AMP 2e-5 (the arm links)
        assert err < 1e-4, (key, err)
    if depth_errors:
        assert visible > 10  # the comparison covered frames with the ball in view
        assert max(depth_errors) < 1e-4  # measured ~1e-6: no pixel flips


# ---------------------------------------------------------------------------- learning with it

@pytest.mark.parametrize("mode", MODES)
def test_symmetrised_policy_is_equivariant(stub_envs, mode):
    """π_sym(o) = ½ (π(o) + M_a π(M_o o)) for a random MLP π satisfies π_sym(M_o o) = M_a π_sym(o);
    the symmetrised value V_sym(o) = ½ (V(o) + V(M_o o)) is invariant. Built on data_augmentation."""
    env, gen = stub_envs[mode], torch.Generator().manual_seed(2)
    torch.manual_seed(0)
    dims = {k: t.dim for k, t in symmetry_tables(env).groups.items()}
    pi = torch.nn.Sequential(torch.nn.Linear(dims["actor"], 64), torch.nn.ELU(), torch.nn.Linear(64, g1.NUM_JOINTS))
    value = torch.nn.Sequential(torch.nn.Linear(dims["actor"] + dims["privileged"], 64), torch.nn.ELU(),
                                torch.nn.Linear(64, 1))
    n = 8

    def pi_sym(obs):
        both, _ = data_augmentation(env=env, obs=obs)
        act = pi(both["actor"])
        return 0.5 * (act[:n] + mirror_actions(act[n:]))

    def v_sym(obs):
        both, _ = data_augmentation(env=env, obs=obs)
        v = value(torch.cat([both["actor"], both["privileged"]], dim=-1))  # the critic's inputs
        return 0.5 * (v[:n] + v[n:])

    with torch.no_grad():
        obs = _random_obs(env, gen, n).select("actor", "privileged")
        mirrored = mirror_observations(env, obs)
        assert torch.allclose(pi_sym(mirrored), mirror_actions(pi_sym(obs)), atol=1e-6)
        assert torch.allclose(v_sym(mirrored), v_sym(obs), atol=1e-6)
        assert not torch.allclose(pi(mirrored["actor"]), mirror_actions(pi(obs["actor"])), atol=1e-3)  # π itself is not


def test_data_augmentation_contract(stub_envs):
    """rsl-rl's contract: originals first, mirrored copies after, the batch doubled; None in, None out."""
    from rsl_rl.extensions import Symmetry

    env, gen = stub_envs["fixed_camera"], torch.Generator().manual_seed(3)
    obs = _random_obs(env, gen, 5)
    actions = torch.randn(5, g1.NUM_JOINTS, generator=gen)
    obs_aug, act_aug = data_augmentation(env=env, obs=obs, actions=actions)
    assert obs_aug.batch_size == torch.Size([10]) and act_aug.shape == (10, g1.NUM_JOINTS)
    mirrored = mirror_observations(env, obs)
    for key in obs.keys():
        assert torch.equal(obs_aug[key][:5], obs[key]) and torch.equal(obs_aug[key][5:], mirrored[key])
    assert torch.equal(act_aug[:5], actions) and torch.equal(act_aug[5:], mirror_actions(actions))
    only_obs, none = data_augmentation(env=env, obs=obs, actions=None)
    assert none is None and torch.equal(only_obs["actor"], obs_aug["actor"])
    none, only_act = data_augmentation(env=env, obs=None, actions=actions)
    assert none is None and torch.equal(only_act, act_aug)
    assert data_augmentation(env=None, obs=None, actions=actions)[1].shape == (10, g1.NUM_JOINTS)
    assert data_augmentation(env=env) == (None, None)
    with pytest.raises(ValueError, match="env"):
        data_augmentation(env=None, obs=obs)
    # through rsl-rl's own extension, resolved from the config string
    sym = Symmetry(env, "pacman_rl.rl.symmetry:data_augmentation", use_data_augmentation=True)
    batch = SimpleNamespace(observations=obs, actions=actions, old_actions_log_prob=torch.zeros(5, 1),
                            values=torch.zeros(5, 1), advantages=torch.zeros(5, 1), returns=torch.zeros(5, 1))
    sym.augment_batch(batch, 5)
    assert torch.equal(batch.observations["privileged"], obs_aug["privileged"]) and batch.returns.shape == (10, 1)
