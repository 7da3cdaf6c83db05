"""The observation groups of the dodge and walk environments, built from simulator state.

Owns the proprioceptive history (term-major, SPEC §5), the sensor-noise model of one frame, and
the groups a learner reads (TensorDict keys):

- ``actor``: 4-frame proprioceptive history, term-major, then the perception part (state oracle:
  ball position and velocity relative to the pelvis in the heading frame, of the ball that
  ``env.ball_source`` gives: the truth or the estimate; camera: the stacked masked depth frames
  that ``Perception`` keeps);
- ``privileged``: what only the critic sees (ground-truth ball, base velocity, every link's pose
  and velocity in the pelvis frame); the critic reads ``actor`` + ``privileged``;
- ``amp`` (with AMP): the body features of the current state (``motions.features``);
- ``teacher`` (distillation): the state oracle's actor observation of the same worlds.

It reads state and the env's command, action and encoder-bias buffers; it decides nothing about
rewards, resets or throws.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from pacman_rl.contract import PROPRIO_TERMS, proprio_terms
from pacman_rl.robot import g1
from pacman_rl.rotations import matrix_to_6d, projected_gravity, quat_to_matrix, rotate_inverse, rotate_yaw_inverse

CRITIC_GROUPS = ("actor", "privileged")
"""The groups the critic reads, in order (the actor's inputs first)."""


def parked_ball_terms(cfg) -> dict[str, torch.Tensor]:
    """The state oracle's ball terms with the ball out of play: at rest at ``throws.park_offset``
    from a robot standing at its home at heading 0 (pelvis at ``base_height_target``). What a
    walk policy warm-started from a state dodge policy holds those inputs at (``train.init_actor``)."""
    x, y, z = cfg.env.throws.park_offset
    return {"ball_pos_h": torch.tensor([x, y, z - cfg.env.base_height_target]), "ball_vel_h": torch.zeros(3)}


def term_major_permutation(terms, history: int) -> torch.Tensor:
    """Index map from the (frames × frame size) history, frame-major, to term-major order."""
    nframe = sum(d for _, d in terms)
    perm, offset = [], 0
    for _, dim in terms:
        for f in range(history):
            perm.extend(f * nframe + offset + k for k in range(dim))
        offset += dim
    return torch.tensor(perm)


class Observations:
    """The observation groups of one ``DodgeEnv`` (see the module docstring)."""

    def __init__(self, env, amp: bool, teacher: bool):
        self.env = env
        sim, ix, dev, n = env.sim, env.sim.index, env.device, env.num_envs
        hist = env.cfg.env.history
        self.amp = amp
        self.teacher = teacher
        self._links = torch.as_tensor(ix.robot_bodies[1:], device=dev)  # robot bodies but the pelvis
        terms = proprio_terms(env.cfg.env.perception)
        self.history = torch.zeros(n, hist, sum(d for _, d in terms), device=dev)  # (N, H, 96 [+1])
        self._perm = term_major_permutation(terms, hist).to(dev)
        self._teacher_frame = sum(d for _, d in PROPRIO_TERMS)  # the gimbal angle comes last: leave it out
        self._teacher_perm = term_major_permutation(PROPRIO_TERMS, hist).to(dev)
        if amp:
            bodies = list(ix.robot_bodies)
            names = [sim.mj_model.body(b).name for b in bodies]
            self._amp_key_ids = torch.tensor([names.index(b) for b in g1.AMP_KEY_BODIES], device=dev)
            self._amp_anchor = names.index(g1.TORSO_BODY)
            self._robot_bodies = torch.as_tensor(bodies, device=dev)
            self.amp_dim = self.amp_features().shape[-1]

    def frame(self, st: dict) -> torch.Tensor:
        """(N, 96 [+1]) one proprioceptive frame as the robot reads it: encoder bias and
        observation noise added under randomisation."""
        env = self.env
        terms = [st["base_ang_vel_b"], projected_gravity(st["quat"]), env.commands,
                 st["joint_pos"] - env.default_joint_pos + env.encoder_bias, st["joint_vel"], env.actions]
        if env.randomize:
            rc = env.cfg.env.randomization
            for k, scale in ((0, rc.noise_ang_vel), (1, rc.noise_gravity), (3, rc.noise_joint_pos),
                             (4, rc.noise_joint_vel)):
                noise = 2 * torch.rand(terms[k].shape, generator=env.gen, device=env.device) - 1
                terms[k] = terms[k] + scale * noise
        if env.perception.mode == "gimbal":
            terms.append(env.perception.gimbal_angle())
        return torch.cat(terms, dim=-1)

    def build(self, st: dict, reset: torch.Tensor, advance: bool = True) -> TensorDict:
        """The groups of the current state. ``advance``: push this step's frame into every
        world's history (once per control step); worlds in ``reset`` get every history slot set
        to it. ``advance=False`` only refills the ``reset`` worlds (the pass after an auto-reset
        whose terminal observation was already built)."""
        env, n = self.env, self.env.num_envs
        frame = self.frame(st)
        kept = torch.cat([self.history[:, 1:], frame.unsqueeze(1)], dim=1) if advance else self.history
        self.history.copy_(torch.where(reset.view(-1, 1, 1), frame.unsqueeze(1).expand_as(self.history), kept))
        proprio = self.history.reshape(n, -1)[:, self._perm]
        ball_pos_h = rotate_yaw_inverse(st["ball_pos_w"] - st["pelvis_pos_w"], st["yaw"])
        ball_vel_h = rotate_yaw_inverse(st["ball_vel_w"] - st["base_lin_vel_w"], st["yaw"])
        seen_pos_h, seen_vel_h = ball_pos_h, ball_vel_h  # the oracle's ball: the truth, or the estimate
        if env.ball_source.mode == "estimator":
            seen_pos_w, seen_vel_w, _, _ = env.seen_ball(st)
            seen_pos_h = rotate_yaw_inverse(seen_pos_w - st["pelvis_pos_w"], st["yaw"])
            seen_vel_h = rotate_yaw_inverse(seen_vel_w - st["base_lin_vel_w"], st["yaw"])
        groups = {"actor": torch.cat([proprio, env.perception.observation(seen_pos_h, seen_vel_h)], dim=-1),
                  "privileged": self.privileged(st, ball_pos_h, ball_vel_h)}
        if self.amp:
            groups["amp"] = self.amp_features()
        if self.teacher:  # what a state-oracle teacher sees of the same worlds (distillation)
            groups["teacher"] = torch.cat([self.state_proprio(), ball_pos_h, ball_vel_h], dim=-1)
        return TensorDict(groups, batch_size=[n], device=env.device)

    def state_proprio(self) -> torch.Tensor:
        """(N, 384) the proprioceptive history as a state-oracle policy or the walk policy reads it:
        term-major, without the gimbal angle (the teacher's and the walk policy's inputs)."""
        n = self.env.num_envs
        return self.history[..., : self._teacher_frame].reshape(n, -1)[:, self._teacher_perm]

    def amp_features(self) -> torch.Tensor:
        """(N, F) AMP body features of the current state (SPEC §5), as the motion clips compute them."""
        from pacman_rl.motions.features import amp_features

        sim, b = self.env.sim, self._robot_bodies
        return amp_features(sim.xpos[:, b], sim.xquat[:, b], self.env.body_lin_vel_w(b), sim.cvel[:, b, :3],
                            self._amp_key_ids, self._amp_anchor)

    def privileged(self, st, ball_pos_h, ball_vel_h) -> torch.Tensor:
        """(N, P) ground truth for the critic: ball (heading frame), its radius and visibility,
        base velocity (body frame), every link's pose and velocity in the pelvis frame."""
        env, sim, links = self.env, self.env.sim, self._links
        quat = st["quat"]
        rot_t = quat_to_matrix(quat).transpose(-1, -2).unsqueeze(1)  # (N, 1, 3, 3) world → pelvis
        rel = sim.xpos[:, links] - st["pelvis_pos_w"].unsqueeze(1)
        link_pos_b = (rot_t @ rel.unsqueeze(-1)).squeeze(-1)  # (N, L, 3)
        link_rot_b = matrix_to_6d(rot_t @ quat_to_matrix(sim.xquat[:, links]))  # (N, L, 6)
        lin = env.body_lin_vel_w(links) - st["base_lin_vel_w"].unsqueeze(1)
        link_lin_b = (rot_t @ lin.unsqueeze(-1)).squeeze(-1)
        link_ang_b = (rot_t @ sim.cvel[:, links, :3].unsqueeze(-1)).squeeze(-1)
        n = env.num_envs
        return torch.cat([
            ball_pos_h, ball_vel_h, sim.ball_radius.unsqueeze(-1),
            env.perception.visible.float().unsqueeze(-1),
            rotate_inverse(quat, st["base_lin_vel_w"]),
            link_pos_b.reshape(n, -1), link_rot_b.reshape(n, -1),
            link_lin_b.reshape(n, -1), link_ang_b.reshape(n, -1),
        ], dim=-1)
