"""DodgeEnv: the G1 dodgeball task as an ``rsl_rl.env.VecEnv`` over a ``BatchedSim``.

Composes the simulator, the launcher and the reward table into one control step (README, "flow of
one control step"): actions → position targets → physics → throws → terminations → rewards →
masked auto-reset → observations. Shapes are (N, …) throughout and nothing in ``step()`` reads a
tensor back to the host, so on CUDA a step is a graph launch plus fused torch work.

The observation groups (``actor``, ``privileged``, ``amp``, ``teacher``) are built by
``envs.observations``; with ``final_obs`` the step also returns the terminal observation of the
worlds it resets (``extras["final_obs"]``, for off-policy bootstrapping of time-outs).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from pacman_rl.config import Config
from pacman_rl.contract import actor_layout
from pacman_rl.envs import barriers as B
from pacman_rl.envs import rewards as R
from pacman_rl.envs.ball_source import BallSource
from pacman_rl.envs.launcher import Launcher, launch_state
from pacman_rl.envs.observations import Observations
from pacman_rl.envs.perception import Perception, camera_randomized
from pacman_rl.envs.rewards import fall_state
from pacman_rl.robot import g1
from pacman_rl.rotations import (
    projected_gravity,
    quat_mul,
    quat_to_matrix,
    rotate_inverse,
    velocity_at,
    yaw_of,
    yaw_quat,
)
from pacman_rl.sim.batched import BatchedSim
from pacman_rl.sim.scene import build_model
from pacman_rl.switch import GOTO_LIMITS, goto_command

TRIAL_STEPS = 120
"""Control steps from a launch in which a hit or a fall fails the throw (2.4 s, SPEC §4); the
benchmark's trial window and the training's learning-curve bookkeeping alike."""
CURVE_COUNTS = ("curve/resolved", "curve/survived", "curve/hits", "curve/falls", "curve/throw_steps",
                "curve/clearance_sum", "curve/barrier_sum", "curve/walk_steps", "curve/walk_vx_err",
                "curve/walk_vy_err", "curve/walk_wz_err")
"""Per-step sums in ``extras["log"]`` that ``pacman-train`` turns into per-iteration rates."""


def _clone_tree(tree):
    """Copies of the tensors of a nested dict (the captured step's outputs are overwritten in place)."""
    if isinstance(tree, dict):
        return {k: _clone_tree(v) for k, v in tree.items()}
    return tree.clone() if isinstance(tree, (torch.Tensor, TensorDict)) else tree


class DodgeEnv(VecEnv):
    """N dodgeball worlds. ``freeze_robot=True`` holds every robot in its reset pose (the statue floor).

    The training recipe is the release's (SPEC §7): a ball parked near the robot between throws,
    the world mix (ball-free worlds; of the thrown-at worlds half stay in place with a zero command
    and half walk home under a P-controller command), reference-state init from the motion clips,
    pushes and physics/sensor randomisation, hits counted for any contact while the ball is live.
    ``pacman-eval`` switches the mix, the init and the randomisation off (``eval_config``).

    On CUDA (``cuda_graph=True``) the whole control step — torch work and warp kernels — is captured
    as one CUDA graph at the third step and replayed from then on: the returned observations,
    rewards, dones and extras are then the same tensors every step, overwritten in place. Settings
    read on the host (``freeze_robot``, a throw schedule) are baked in at capture; change them
    through ``set_throw_schedule`` / ``set_freeze_robot``, which drop the graph.
    """

    def __init__(self, cfg: Config, freeze_robot: bool = False, cuda_graph: bool | None = None,
                 amp_features: bool = False, final_obs: bool = False):
        env = cfg.env
        self.cfg = cfg
        self.layout = actor_layout(env.history, env.perception, env.camera.frame_offsets)
        self.sim = BatchedSim(build_model(cfg.sim, gimbal=env.perception == "gimbal"), env.num_envs,
                              cfg.device, cfg.sim.substeps, cfg.sim.nconmax, cfg.sim.njmax,
                              cfg.env.rewards.self_collision_force, motor_model=cfg.sim.motor_model,
                              camera_per_world=camera_randomized(env))
        self.device = self.sim.torch_device
        self.num_envs = env.num_envs
        self.num_actions = g1.NUM_JOINTS
        self.dt = self.sim.control_dt
        self.physics_dt = cfg.sim.timestep
        self.max_episode_length = int(round(env.episode_length_s / self.dt))
        self.freeze_robot = freeze_robot
        self.terminate_on_hit = True
        """A hit ends the episode (training, reset regime); the deployment regime plays on."""
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        if max(env.throws.radius) > self.sim.geom_size[0, self.sim.index.ball_geom, 0].item() + 1e-6:
            raise ValueError(f"env.throws.radius: upper bound {env.throws.radius[1]} exceeds the "
                             f"scene's compiled ball radius {self.sim.ball_radius[0].item():.3f} m")
        self.launcher = Launcher(env.throws, self.num_envs, self.device, self.gen, self.dt)
        self.perception = Perception(env, cfg.sim, self.sim, self.gen)
        self.ball_source = BallSource(cfg, self.sim)
        """What the state-oracle observation and the Joint-CBF projection read of the ball
        (``env.ball_source``: the truth, or the estimate from the env's own camera)."""

        dev, n, ix = self.device, self.num_envs, self.sim.index
        f32 = dict(device=dev, dtype=torch.float32)
        self._jq = torch.as_tensor(ix.joint_qpos, device=dev)
        self._jv = torch.as_tensor(ix.joint_qvel, device=dev)
        self._feet = torch.as_tensor(ix.foot_bodies, device=dev)
        self.default_joint_pos = torch.tensor(g1.DEFAULT_JOINT_POS, **f32)
        self.action_scale = torch.tensor(g1.ACTION_SCALE, **f32)
        self.action_reach = g1.action_reach(ix.joint_range)
        """(29,) per joint, the action that reaches its farther limit (bounded learners' span)."""
        lo, hi = torch.tensor(ix.joint_range, **f32).unbind(-1)
        mid, half = (lo + hi) / 2, (hi - lo) / 2 * env.rewards.soft_joint_limit
        self._soft_lo, self._soft_hi = mid - half, mid + half
        self._robot_nq = ix.ball_qpos.start  # robot coordinates come first in qpos/qvel
        self._robot_nv = ix.ball_qvel.start
        self._park_offset = torch.tensor(env.throws.park_offset[:2], **f32)
        self._park_height = float(env.throws.park_offset[2])
        self._unit_quat = torch.tensor([1.0, 0.0, 0.0, 0.0], **f32)
        hc = env.home
        self._home_limits = torch.tensor([math.inf, math.inf, hc.max_ang_vel], **f32)
        self._goto_limits = torch.tensor(GOTO_LIMITS, **f32)  # on the device: no host copy in the captured step
        bc = env.barriers
        self.link_table = B.LinkTable.from_model(self.sim.mj_model, ix, margin=bc.margin,
                                                 spacing=bc.point_spacing, device=dev)
        self._frames = B.robot_frames(self.sim, ix.root_body)
        self.joint_cbf: B.JointCBF | None = None
        """Joint-CBF of the last step's decision (joint_cbf modes)."""
        self.link_cbf: B.LinkCBF | None = None
        """Link-CBF of the last step's state (every mode: the reward row, the learning curves)."""

        self.actions = torch.zeros(n, self.num_actions, **f32)
        self.last_actions = torch.zeros_like(self.actions)
        self.commands = torch.zeros(n, 3, **f32)
        """(N, 3) body-frame twist command (vx, vy, ωz) of the observation: the P-controller's in
        walk-home worlds, zero elsewhere (the walk env and the deployment regime set their own)."""
        self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=dev)
        self.home_xy = torch.zeros(n, 2, **f32)
        self.home_yaw = torch.zeros(n, **f32)
        self.home_world = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) this episode walks home after displacements (``env.home``)."""
        self.handover_world = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) this episode's throws are handed over from a frozen walk policy (``env.handover``)."""
        self.dodge_steps_left = torch.zeros(n, dtype=torch.long, device=dev)
        """(N,) hand-over worlds: control steps left in which the policy acts after the last launch."""
        self.walk_acting = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) the frozen walk policy acts at the coming step (hand-over worlds between throws)."""
        self.walk_index = torch.zeros(n, dtype=torch.long, device=dev)
        """(N,) hand-over worlds: which walk policy of the pool (``env.handover.walk_policy``) this episode has."""
        self.wander_world = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) hand-over worlds whose walk policy walks on random commands (``env.handover.wander_fraction``)."""
        self.walking_world = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) worlds whose policy walks on random commands and dodges (``env.walking``)."""
        self.random_command = torch.zeros(n, 3, device=dev)
        """(N, 3) the random velocity command of the wandering and walking worlds (``env.walk``'s draws)."""
        self._random_command_timer = torch.zeros(n, device=dev)
        from pacman_rl.envs.walk import command_ranges

        self._command_ranges = command_ranges(env.walk, dev)

        self.collapse_time = torch.zeros(n, **f32)
        self.reset_qpos = self.sim.default_qpos.expand(n, -1).clone()
        self.motions = None
        if env.reference_init > 0:
            from pacman_rl.motions.features import load_motion_library

            self.motions = load_motion_library(env.motion_dir or None, dev)

        rc = env.randomization
        self.randomize = rc.enabled
        """Physics and proprioceptive randomisation of ``env.randomization`` (training only)."""
        self.encoder_bias = torch.zeros(n, self.num_actions, **f32)
        """(N, 29) this episode's joint-angle reading error, rad (0 without randomisation)."""
        self.push_timer = torch.full((n,), math.inf, **f32)
        self._foot_geoms = torch.as_tensor(np.concatenate(ix.foot_geoms), device=dev)
        self._torso = int(mujoco.mj_name2id(self.sim.mj_model, mujoco.mjtObj.mjOBJ_BODY, g1.TORSO_BODY))
        self._torso_ipos = self.sim.body_ipos[0, self._torso].clone()
        f = lambda v: torch.tensor(v, **f32)  # noqa: E731
        self._push_lin, self._push_ang = f(rc.push_lin_vel), f(rc.push_ang_vel)
        self._com_offset = f(rc.torso_com_offset)

        self.trial_open = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) the latest throw's trial is still open (no hit, no fall, inside ``TRIAL_STEPS``)."""
        self.trial_steps = torch.zeros(n, dtype=torch.long, device=dev)
        self._ball_vel_prev = torch.zeros(n, 3, **f32)
        self._reward_terms = {name: row for name, row in self._reward_table().items() if row[0] != 0}
        self.episode_sums = {name: torch.zeros(n, **f32) for name in self._reward_terms}

        self.last_hit = torch.zeros(n, dtype=torch.bool, device=dev)
        """(N,) the ball hit the robot during the last step (before auto-reset)."""
        self.last_fall = torch.zeros_like(self.last_hit)
        """(N,) the robot fell during the last step (before auto-reset)."""
        self.last_flight_end = torch.zeros_like(self.last_hit)
        """(N,) a throw's flight ended without a hit during the last step."""
        self.amp = amp_features
        """Add the ``amp`` observation group (features of s) and ``extras["amp_next"]`` (of s′)."""
        self.final_obs = final_obs
        """Return ``extras["final_obs"]``: the observation of the state a step ended in, before
        the auto-reset (the worlds it did not reset: the same as the returned observation)."""
        self.observations = Observations(self, amp_features, teacher=bool(cfg.train.distill.teacher))
        self.walk_policies = self._load_walk_policies() if env.handover.fraction > 0 else []
        """The frozen walk exports of the hand-over worlds (TorchScript on the env's device), the pool
        each hand-over episode draws its walk policy from."""
        self.amp_obs_dim = self.observations.amp_dim if amp_features else None
        self.use_cuda_graph = (cfg.sim.cuda_graph if cuda_graph is None else cuda_graph) and self.sim.device == "cuda"
        self._graph = None
        self._graph_out = None
        self._eager_steps = 0
        self._actions_in = torch.zeros(n, self.num_actions, **f32)
        self.reset_all()

    @property
    def num_actor_obs(self) -> int:
        return max(s.stop for s in self.layout.values())

    # ------------------------------------------------------------------ state read-outs

    def _state(self) -> dict[str, torch.Tensor]:
        sim, ix = self.sim, self.sim.index
        qpos, qvel = sim.qpos, sim.qvel
        quat = qpos[:, 3:7]
        yaw = yaw_of(quat)
        pelvis = qpos[:, 0:3]
        ball_pos = qpos[:, ix.ball_qpos][:, :3]
        ball_vel = qvel[:, ix.ball_qvel][:, :3]
        return dict(
            quat=quat, yaw=yaw, pelvis_pos_w=pelvis,
            base_lin_vel_w=qvel[:, 0:3], base_ang_vel_b=qvel[:, 3:6],  # free joint: ω in the body frame
            joint_pos=qpos[:, self._jq], joint_vel=qvel[:, self._jv],
            ball_pos_w=ball_pos, ball_vel_w=ball_vel,
        )

    def body_lin_vel_w(self, bodies: torch.Tensor) -> torch.Tensor:
        """World linear velocity of body origins (N, B, 3) from com-based ``cvel``."""
        com = self.sim.subtree_com[:, self.sim.index.root_body].unsqueeze(1)
        return velocity_at(self.sim.cvel[:, bodies], self.sim.xpos[:, bodies], com)  # (N, B, 3)

    # ------------------------------------------------------------------ VecEnv

    def get_observations(self) -> TensorDict:
        # a copy: with a captured step the buffers are overwritten by the next step, while rsl-rl
        # keeps the observations it acted on until that step has returned
        return self._obs.clone() if self.use_cuda_graph else self._obs

    def step(self, actions: torch.Tensor):
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions: expected shape ({self.num_envs}, {self.num_actions}), "
                             f"got {tuple(actions.shape)}")
        self._actions_in.copy_(actions)
        if not self.use_cuda_graph:
            return self._step()
        if self._graph is None:
            if self._eager_steps < 2:  # warm-up: compiles kernels and captures the warp graphs
                self._eager_steps += 1
                return self._step()
            self._capture()
        self._graph.replay()
        obs, reward, done, extras = self._graph_out
        return obs.clone(), reward.clone(), done.clone(), _clone_tree(extras)

    def _capture(self) -> None:
        graph = torch.cuda.CUDAGraph()
        if hasattr(graph, "register_generator_state"):
            graph.register_generator_state(self.gen)
            if self.ball_source.estimator is not None:  # the estimator input's noise has a stream of its own
                graph.register_generator_state(self.ball_source.gen)
        torch.cuda.synchronize()
        with self.sim.recorded_by_torch(), torch.cuda.graph(graph):
            self._graph_out = self._step()
        self._graph = graph

    def drop_graph(self) -> None:
        """Forget the captured step (the next steps run eagerly, then capture again)."""
        self._graph, self._graph_out, self._eager_steps = None, None, 0

    def set_freeze_robot(self, freeze: bool) -> None:
        self.freeze_robot = freeze
        self.drop_graph()

    def reset_all(self) -> TensorDict:
        """Start a new episode in every world (e.g. after ``set_throw_schedule``); returns the observations."""
        everyone = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._reset(everyone)
        self.walk_acting.copy_(self.handover_world)
        self.sim.forward()
        self._update_commands(everyone)
        self._perceive(everyone)
        self._obs = self.observations.build(self._state(), everyone)
        return self.get_observations()

    def launch(self, mask: torch.Tensor, throws, lead: bool = False) -> None:
        """Fire ``throws`` (one per world, fields (N, …)) now in the worlds of ``mask`` (host-driven
        protocols such as the deployment and walking regimes; call between steps). ``lead``: aim
        where the robot will be at the planned arrival if it keeps its base velocity (a walking
        target), else where it is."""
        st = self._state()
        lead_vel = st["base_lin_vel_w"][:, :2] if lead else None
        pos_w, vel_w, aim_w = launch_state(throws, st["pelvis_pos_w"][:, :2], st["yaw"], lead_vel, self.physics_dt)
        self._write_ball(mask, pos_w, vel_w, throws.radius, torch.zeros_like(mask))
        lau = self.launcher
        lau.in_flight |= mask
        lau.flight_elapsed.masked_fill_(mask, 0.0)
        lau.aim_w.copy_(torch.where(mask.unsqueeze(-1), aim_w, lau.aim_w))
        lau.flight_time.copy_(torch.where(mask, throws.flight_time, lau.flight_time))
        lau.up.copy_(torch.where(mask, throws.up, lau.up))
        lau.throws_fired += mask.long()
        self.trial_open |= mask
        self.trial_steps.masked_fill_(mask, 0)
        self.sim.forward()

    def set_throw_schedule(self, throws, delays: torch.Tensor) -> None:
        """Replay ``throws`` (fields (N, K, …)) after ``delays`` (N, K) s; see ``Launcher.set_schedule``."""
        self.launcher.set_schedule(throws, delays)
        self.drop_graph()

    def _step(self):
        sim, ix = self.sim, self.sim.index
        actions = self._actions_in
        acting = self.walk_acting.clone()  # the worlds whose action this step is the walk policy's
        if self.walk_policies:
            proprio = self.observations.state_proprio()
            walk = self.walk_policies[0](proprio)
            for k, module in enumerate(self.walk_policies[1:], start=1):  # each world its episode's walk policy
                walk = torch.where((self.walk_index == k).unsqueeze(-1), module(proprio), walk)
            actions = torch.where(acting.unsqueeze(-1), walk, actions)
        self.last_actions.copy_(self.actions)
        self.actions.copy_(actions)
        q_target = self.default_joint_pos + self.action_scale * self.actions
        if self.freeze_robot:
            self._hold_reset_pose()
        ctrl = sim.target.clone()  # the gimbal's column keeps its target
        ctrl[:, : self.num_actions] = q_target
        barrier = self.cfg.env.barrier
        if barrier in ("joint_cbf", "joint_cbf_filter"):
            self.joint_cbf = self._joint_cbf(q_target)
            # joint_cbf_filter (evaluation) always executes q + v*·Δt; joint_cbf while training too,
            # as the release does (``barriers.filter_in_training``)
            if barrier == "joint_cbf_filter" or self.cfg.env.barriers.filter_in_training:
                ctrl[:, : self.num_actions] = self.joint_cbf.target
        if self.randomize and not self.freeze_robot:
            self._push()
        self.perception.aim(sim.qpos[:, ix.ball_qpos][:, :3], self.launcher.in_flight, ctrl,
                            self.ball_source.estimate)
        sim.step(ctrl)
        self.episode_length_buf += 1

        st = self._state()
        live = self.launcher.in_flight.clone()
        # a hit: any contact of the live ball with the robot (also after a bounce), or a velocity
        # jump of the ball that no floor contact explains (a contact the list missed)
        jump = (st["ball_vel_w"] - self._ball_vel_prev).norm(dim=-1) > self.cfg.env.throws.hit_velocity_jump
        hit = live & (sim.ball_hit.bool() | (jump & ~sim.ball_floor.bool()))
        self.link_cbf = self._link_cbf(st, live)
        fire, pos_w, vel_w, radius, park = self.launcher.update(
            st["ball_pos_w"], st["pelvis_pos_w"][:, :2], st["yaw"], st["base_lin_vel_w"][:, :2], self.physics_dt)
        if self.walk_policies:  # the policy takes each throw from the next step, for the trial window
            handed = fire & self.handover_world
            # a wandering world's station is where its throw found the robot (the station-hold reward)
            moved = (handed & self.wander_world).unsqueeze(-1)
            self.home_xy.copy_(torch.where(moved, st["pelvis_pos_w"][:, :2], self.home_xy))
            self.home_yaw.copy_(torch.where(moved.squeeze(-1), st["yaw"], self.home_yaw))
            self.dodge_steps_left.copy_(torch.where(handed, TRIAL_STEPS, (self.dodge_steps_left - 1).clamp(min=0)))
            # the walk policy's time before the next throw counts from the end of that window
            self.launcher.timer.add_(torch.where(handed, TRIAL_STEPS * self.dt, 0.0))

        # terminations
        fall, collapse_time = fall_state(st["pelvis_pos_w"][:, 2], projected_gravity(st["quat"]),
                                         self.collapse_time, self.dt, self.cfg.env)
        self.collapse_time.copy_(collapse_time)
        nan = ~(torch.isfinite(sim.qpos).all(-1) & torch.isfinite(sim.qvel).all(-1))
        terminated = ((hit & self.terminate_on_hit) | fall) & ~nan
        time_out = (self.episode_length_buf >= self.max_episode_length) | nan

        reward = torch.where(nan, 0.0, self._rewards(st, live, fall))  # a NaN world: reset, no reward
        self.last_hit.copy_(hit)
        self.last_fall.copy_(fall & ~nan)
        self.last_flight_end.copy_(self.launcher.ended)

        # ball writes: launches and parked balls (flight ended), then auto-reset
        done = terminated | time_out
        curve = self._trials(hit, fall & ~nan, fire & ~done, done, live, st)
        self._write_ball(fire & ~done, pos_w, vel_w, radius, park & ~done)
        extras = {"time_outs": time_out & ~terminated, "log": self._log(hit, fall, fire, nan, done, curve)}
        if self.walk_policies:
            extras["policy_acted"] = ~acting  # PPO leaves the walk policy's steps out of its policy gradient
            extras["log"]["handover/walk_acting"] = acting.float().mean()
        if self.amp:
            extras["amp_next"] = self.observations.amp_features()  # s′ before auto-reset
        first_pass = not self.final_obs  # with final_obs the pass after the reset only refills reset worlds
        if self.final_obs:  # the terminal observation first, then the reset worlds' first
            nobody = torch.zeros_like(done)
            self._update_commands(nobody)
            self._perceive(nobody)
            final = self.observations.build(self._state(), nobody)
        self._reset(done)
        self.walk_acting.copy_(self.handover_world & (self.dodge_steps_left == 0))
        sim.forward()
        self._update_commands(done, tick=first_pass)
        self._perceive(done, advance=first_pass)
        self._obs = self.observations.build(self._state(), done, advance=first_pass)
        if self.final_obs:
            extras["final_obs"] = final.apply(lambda f, o: torch.where(nan.view(-1, *[1] * (f.dim() - 1)), o, f),
                                              self._obs)  # a NaN world bootstraps from its reset
        return self._obs, reward, done, extras

    # ------------------------------------------------------------------ pieces of the step

    def _load_walk_policies(self) -> list:
        """The hand-over worlds' frozen walk exports (``env.handover.walk_policy``), each checked to
        be a walk policy of this proprioceptive layout, on the env's device."""
        from pacman_rl.contract import check_policy, load_policy, resolve_export

        modules = []
        for given in self.cfg.env.handover.walk_policy:
            path = resolve_export(given, "env.handover.walk_policy")
            module, meta = load_policy(path)
            if meta.get("perception") != "none":
                raise ValueError(f"env.handover.walk_policy {path}: a walk policy has perception 'none', "
                                 f"this one has {meta.get('perception')!r}")
            check_policy(module, self.observations.state_proprio().shape[-1], str(path), "walk observation")
            for p in module.parameters():
                p.requires_grad_(False)
            modules.append(module.to(self.device).eval())
        return modules

    def _hold_reset_pose(self) -> None:
        """The statue: every robot coordinate back to its reset pose, at rest (a gimbal keeps
        its own: its servo still aims the camera)."""
        qpos, qvel = self.sim.qpos.clone(), self.sim.qvel.clone()
        ix = self.sim.index
        gimbal = None if ix.gimbal_qpos is None else (qpos[:, ix.gimbal_qpos].clone(),
                                                      qvel[:, ix.gimbal_qvel].clone())
        qpos[:, : self._robot_nq] = self.reset_qpos[:, : self._robot_nq]
        qvel[:, : self._robot_nv] = 0.0
        if gimbal is not None:
            qpos[:, ix.gimbal_qpos], qvel[:, ix.gimbal_qvel] = gimbal
        self.sim.qpos.copy_(qpos)
        self.sim.qvel.copy_(qvel)

    def _push(self) -> None:
        """Random pelvis velocity kicks in the worlds whose push timer ran out (``env.randomization``)."""
        rc, n = self.cfg.env.randomization, self.num_envs
        self.push_timer -= self.dt
        kick = (self.push_timer <= 0).unsqueeze(-1)
        u = 2 * torch.rand(n, 6, generator=self.gen, device=self.device) - 1
        qvel = self.sim.qvel.clone()
        ang_b = rotate_inverse(self.sim.qpos[:, 3:7], u[:, 3:] * self._push_ang)  # world Δω → body frame
        qvel[:, 0:3] += torch.where(kick, u[:, :3] * self._push_lin, torch.zeros_like(ang_b))
        qvel[:, 3:6] += torch.where(kick, ang_b, torch.zeros_like(ang_b))
        self.sim.qvel.copy_(qvel)
        self.push_timer.copy_(torch.where(kick.squeeze(-1), self._uniform(rc.push_interval), self.push_timer))

    def _uniform(self, rng: tuple[float, float], *shape: int) -> torch.Tensor:
        lo, hi = rng
        return lo + (hi - lo) * torch.rand(self.num_envs, *shape, generator=self.gen, device=self.device)

    def _update_commands(self, reset: torch.Tensor, tick: bool = True) -> None:
        """Walk-home worlds: the P-controller twist toward home and the home heading (``env.home``);
        zero elsewhere. With no walk-home worlds the commands are left as set (the deployment
        regime's go-to controller writes them). ``tick``: a control step has passed since the last
        call (command timers run; the P-controller has none)."""
        hc = self.cfg.env.home
        if hc.fraction <= 0 and not self.walk_policies and self.cfg.env.walking.fraction <= 0:
            return
        st = self._state()
        pos, yaw = st["pelvis_pos_w"][:, :2], st["yaw"]
        cmd = goto_command(pos, yaw, self.home_xy, self.home_yaw, hc.kp, hc.kp, self._home_limits, hc.max_lin_vel)
        cmd = torch.where(self.home_world.unsqueeze(-1), cmd, torch.zeros_like(cmd))
        if self.cfg.env.handover.wander_fraction > 0 or self.cfg.env.walking.fraction > 0:
            self._draw_random_commands(reset, tick)
        if self.walk_policies:  # the walk policy of a hand-over world: the deploy loop's go-to command,
            # or a wandering world's random command
            walk_cmd = goto_command(pos, yaw, self.home_xy, self.home_yaw, limits=self._goto_limits)
            walk_cmd = torch.where(self.wander_world.unsqueeze(-1), self.random_command, walk_cmd)
            cmd = torch.where(self.walk_acting.unsqueeze(-1), walk_cmd, cmd)
        cmd = torch.where(self.walking_world.unsqueeze(-1), self.random_command, cmd)
        self.commands.copy_(cmd)

    def _draw_random_commands(self, reset: torch.Tensor, tick: bool) -> None:
        """The random commands of the wandering hand-over worlds and the walking worlds: a new one
        where the episode restarts or the current one has been held its time (``env.walk``: ranges,
        hold times)."""
        from pacman_rl.envs.walk import walk_commands

        if tick:
            self._random_command_timer -= self.dt
        new = reset | (self._random_command_timer <= 0.0)
        cmd, hold = walk_commands(torch.rand(self.num_envs, 5, generator=self.gen, device=self.device),
                                  self._command_ranges, self.cfg.env.walk)
        self.random_command.copy_(torch.where(new.unsqueeze(-1), cmd, self.random_command))
        self._random_command_timer.copy_(torch.where(new, hold, self._random_command_timer))

    def _trials(self, hit, fall, fire, done, live, st) -> dict[str, torch.Tensor]:
        """Learning-curve bookkeeping: each throw's trial runs from its launch until a hit, a fall or
        ``TRIAL_STEPS`` control steps (survived); one still open when the next throw comes is
        survived too, one cut by a time-out is dropped. And the walking worlds' (``env.walking``)
        command-tracking error outside their trial windows, per axis (vx, vy in the body frame,
        ωz), as the walking regime measures it (which also leaves out the
        settling steps after a command change). Returns this step's per-world counts."""
        open_ = self.trial_open
        steps = self.trial_steps + open_.long()
        hits = open_ & hit
        falls = open_ & fall & ~hit
        survived = open_ & ~hits & ~falls & ((steps >= TRIAL_STEPS) | fire)
        resolved = hits | falls | survived
        self.trial_open.copy_((open_ & ~resolved & ~done) | fire)
        self.trial_steps.copy_(torch.where(fire, torch.zeros_like(steps), steps))
        lc = self.link_cbf
        walking = self.walking_world & ~open_ & ~done  # the command held over this step, outside a trial
        if self.cfg.env.walking.fraction > 0:
            vel = torch.cat([rotate_inverse(st["quat"], st["base_lin_vel_w"])[:, :2], st["base_ang_vel_b"][:, 2:]], -1)
            err = torch.where(walking.unsqueeze(-1), (vel - self.commands).abs(), 0.0)
        else:  # no walking worlds: nothing to rotate on the step's hot path
            err = torch.zeros_like(self.commands)
        return {"curve/resolved": resolved, "curve/survived": survived, "curve/hits": hits, "curve/falls": falls,
                "curve/throw_steps": live, "curve/clearance_sum": torch.where(live, lc.h.min(dim=-1).values, 0.0),
                "curve/barrier_sum": torch.where(live, lc.r_clear, 0.0), "curve/walk_steps": walking,
                "curve/walk_vx_err": err[:, 0], "curve/walk_vy_err": err[:, 1], "curve/walk_wz_err": err[:, 2]}

    def _threat(self, st: dict, in_flight: torch.Tensor, sensing_range: float = math.inf):
        """Link points (N, P, 3) ×2 and the barrier gate (N,) for the current state."""
        pos, vel = B.link_points(self.link_table, self._frames)
        gate = B.threat_gate(in_flight, st["ball_vel_w"], self.cfg.env.barriers.min_ball_speed,
                             st["ball_pos_w"] - st["pelvis_pos_w"], sensing_range)
        return pos, vel, gate

    def _perceive(self, reset: torch.Tensor, advance: bool = True) -> None:
        """After the step's state is final: the policy's perception and the ball source (see
        ``Perception.update`` for ``reset`` and ``advance``)."""
        self.perception.update(reset, self.launcher.in_flight, advance=advance)
        self.ball_source.update(reset, advance=advance)

    def seen_ball(self, st: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(pos_w, vel_w, live, radius) of the ball as the oracle and the projection read it
        (``env.ball_source``); where an estimate has no track: the parked ball, at rest, not live."""
        park_w = self._park_qpos(self.home_xy,
                                 torch.full_like(self.sim.ball_radius, self.cfg.env.estimator.ball_radius))
        return self.ball_source.ball(st, self.launcher.in_flight, park_w[:, :3])

    def _joint_cbf(self, q_target: torch.Tensor) -> B.JointCBF:
        """The Joint-CBF of the state the policy acted on, for its target ``q_target`` (N, 29):
        the +filter's (``joint_cbf_filter``, evaluation) with the ball of ``env.ball_source``, the
        joint_cbf cells' training terms (shaping, executed projection) with the true ball."""
        st, bc = self._state(), self.cfg.env.barriers
        if self.cfg.env.barrier == "joint_cbf_filter":
            ball_pos_w, ball_vel_w, live, radius = self.seen_ball(st)
        else:
            ball_pos_w, ball_vel_w, live, radius = (st["ball_pos_w"], st["ball_vel_w"], self.launcher.in_flight,
                                                    self.sim.ball_radius)
        st = dict(st, ball_pos_w=ball_pos_w, ball_vel_w=ball_vel_w)
        pos, vel, gate = self._threat(st, live, bc.sensing_range)
        return B.joint_cbf(self.link_table, self._frames, pos, vel, st["ball_pos_w"], st["ball_vel_w"],
                           radius, gate, st["joint_pos"], q_target, self.dt,
                           alpha=bc.joint_alpha, d_buf=bc.buffer, delta_max=bc.urgency_max,
                           t_alert=bc.urgency_time, d_safe=bc.safe_distance)

    def _link_cbf(self, st: dict, in_flight: torch.Tensor) -> B.LinkCBF:
        bc = self.cfg.env.barriers
        pos, vel, gate = self._threat(st, in_flight)
        return B.link_cbf(st["ball_pos_w"], st["ball_vel_w"], self.sim.ball_radius, pos, vel,
                          self.link_table.radius, gate, alpha=bc.link_alpha, clip=bc.link_clip)

    def _park_qpos(self, home_xy: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
        """(N, 7) qpos of a ball out of play: home + ``throws.park_offset``, lying on the floor."""
        z = torch.clamp(radius, min=self._park_height).unsqueeze(-1)  # (N, 1)
        quat = self._unit_quat.expand(home_xy.shape[0], 4)
        return torch.cat([home_xy + self._park_offset, z, quat], dim=-1)

    def _write_ball(self, fire, pos_w, vel_w, radius, park) -> None:
        ix = self.sim.index
        qpos, qvel = self.sim.qpos.clone(), self.sim.qvel.clone()
        parked = self._park_qpos(self.home_xy, self.sim.ball_radius)
        launch_q = torch.cat([pos_w, parked[:, 3:]], dim=-1)
        ball_q = torch.where(fire.unsqueeze(-1), launch_q, qpos[:, ix.ball_qpos])
        ball_q = torch.where(park.unsqueeze(-1), parked, ball_q)
        v = ix.ball_qvel.start
        ball_v = torch.where(fire.unsqueeze(-1), torch.cat([vel_w, torch.zeros_like(vel_w)], -1), qvel[:, ix.ball_qvel])
        ball_v = torch.where(park.unsqueeze(-1), torch.zeros_like(ball_v), ball_v)
        qpos[:, ix.ball_qpos] = ball_q
        qvel[:, v : v + 6] = ball_v
        self.sim.qpos.copy_(qpos)
        self.sim.qvel.copy_(qvel)
        self.sim.set_ball_radius(fire, radius)
        self._ball_vel_prev.copy_(ball_v[:, :3])

    def _reset(self, mask: torch.Tensor) -> None:
        """Masked in-place reset: a random heading, and the default stand (small joint noise) or a
        random motion-clip frame (``env.reference_init``); the ball parked; this episode's world
        type (ball-free / stay / walk home) and randomisation drawn."""
        env, n, dev = self.cfg.env, self.num_envs, self.device
        qpos = self.sim.default_qpos.expand(n, -1).clone()
        qvel = torch.zeros_like(self.sim.qvel)
        yaw = torch.zeros(n, device=dev)
        if env.reset_yaw:
            yaw = (2 * torch.rand(n, generator=self.gen, device=dev) - 1) * torch.pi
        qpos[:, 3:7] = yaw_quat(yaw)
        noise = (2 * torch.rand(n, self.num_actions, generator=self.gen, device=dev) - 1)
        qpos[:, self._jq] += env.reset_joint_noise * noise
        if self.motions is not None:
            self._reference_state(qpos, qvel, yaw, torch.rand(n, generator=self.gen, device=dev) < env.reference_init)
        home_xy = qpos[:, :2]
        qpos[:, self.sim.index.ball_qpos] = self._park_qpos(home_xy, self.sim.ball_radius)
        self.sim.write_state(mask, qpos, qvel)
        m1 = mask.unsqueeze(-1)
        self.reset_qpos.copy_(torch.where(m1, qpos, self.reset_qpos))
        self.home_xy.copy_(torch.where(m1, home_xy, self.home_xy))
        self.home_yaw.copy_(torch.where(mask, yaw, self.home_yaw))
        for buf in (self.actions, self.last_actions):
            buf.masked_fill_(m1, 0.0)
        self.episode_length_buf.masked_fill_(mask, 0)
        self.collapse_time.masked_fill_(mask, 0.0)
        self.trial_open.masked_fill_(mask, False)
        self.trial_steps.masked_fill_(mask, 0)
        self._ball_vel_prev.masked_fill_(m1, 0.0)
        for s in self.episode_sums.values():
            s.masked_fill_(mask, 0.0)
        self.launcher.reset(mask)
        self.perception.perturb_camera(mask)
        if self.ball_source.estimator is not None:  # the estimator's own camera: its occluders too
            self.ball_source.camera.draw_occluders(mask, self.ball_source.gen)
        thrown_at = ~self.launcher.standing
        if self.walk_policies:
            u = torch.rand(n, 3, generator=self.gen, device=dev)
            hand = thrown_at & (u[:, 0] < env.handover.fraction)
            self.handover_world.copy_(torch.where(mask, hand, self.handover_world))
            pick = (u[:, 1] * len(self.walk_policies)).long().clamp(max=len(self.walk_policies) - 1)
            self.walk_index.copy_(torch.where(mask, pick, self.walk_index))
            wander = hand & (u[:, 2] < env.handover.wander_fraction)
            self.wander_world.copy_(torch.where(mask, wander, self.wander_world))
            self.dodge_steps_left.masked_fill_(mask, 0)
            thrown_at = thrown_at & ~hand  # a hand-over world's walking home is the walk policy's
        if env.walking.fraction > 0:  # walking worlds walk on their own commands: not home worlds
            walking = thrown_at & (torch.rand(n, generator=self.gen, device=dev) < env.walking.fraction)
            self.walking_world.copy_(torch.where(mask, walking, self.walking_world))
            thrown_at = thrown_at & ~walking
        home = thrown_at & (torch.rand(n, generator=self.gen, device=dev) < env.home.fraction)
        self.home_world.copy_(torch.where(mask, home, self.home_world))
        if self.randomize:
            self._randomize_episode(mask)

    def _reference_state(self, qpos, qvel, yaw, use) -> None:
        """Overwrite the robot part of ``qpos``/``qvel`` (N, ·) with random motion-clip frames where
        ``use`` (N,): joint angles and velocities, root height, tilt and velocities, the clip's
        heading turned to ``yaw`` (N,)."""
        ref = self.motions.sample_states(self.num_envs, self.gen)
        turn = yaw_quat(yaw - yaw_of(ref["root_quat"]))
        quat = quat_mul(turn, ref["root_quat"])
        lin_w = quat_to_matrix(turn) @ ref["root_lin_vel_w"].unsqueeze(-1)
        ang_b = rotate_inverse(ref["root_quat"], ref["root_ang_vel_w"])  # a heading turn leaves it unchanged
        u = use.unsqueeze(-1)
        qpos[:, 2:3] = torch.where(u, ref["root_height"].unsqueeze(-1), qpos[:, 2:3])
        qpos[:, 3:7] = torch.where(u, quat, qpos[:, 3:7])
        qpos[:, self._jq] = torch.where(u, ref["joint_pos"], qpos[:, self._jq])
        qvel[:, 0:3] = torch.where(u, lin_w.squeeze(-1), qvel[:, 0:3])
        qvel[:, 3:6] = torch.where(u, ang_b, qvel[:, 3:6])
        qvel[:, self._jv] = torch.where(u, ref["joint_vel"], qvel[:, self._jv])

    def _randomize_episode(self, mask: torch.Tensor) -> None:
        """Per-episode draws of ``env.randomization``: encoder bias, foot friction, torso com offset,
        the first push time."""
        rc, n = self.cfg.env.randomization, self.num_envs
        m1 = mask.unsqueeze(-1)
        bias = rc.encoder_bias * (2 * torch.rand(n, self.num_actions, generator=self.gen, device=self.device) - 1)
        self.encoder_bias.copy_(torch.where(m1, bias, self.encoder_bias))
        self.push_timer.copy_(torch.where(mask, self._uniform(rc.push_interval), self.push_timer))
        friction = self.sim.geom_friction[:, self._foot_geoms, 0]  # (N, G)
        draw = self._uniform(rc.foot_friction).unsqueeze(-1).expand_as(friction)
        self.sim.geom_friction[:, self._foot_geoms, 0] = torch.where(m1, draw, friction)
        offset = self._com_offset * (2 * torch.rand(n, 3, generator=self.gen, device=self.device) - 1)
        ipos = self.sim.body_ipos[:, self._torso]
        ipos.copy_(torch.where(m1, self._torso_ipos + offset, ipos))

    # ------------------------------------------------------------------ rewards

    def _reward_table(self):
        """name → (weight, term(state) → (N,)). One entry per row of SPEC §7; rows of weight 0 are
        dropped when the table is built."""
        w = self.cfg.env.rewards
        rc = self.cfg.env.rewards
        env = self.cfg.env
        standing = lambda: ~self.walking_world  # noqa: E731  (the station rows: not for walking worlds)
        dodging = lambda: ~self.walking_world | self.trial_open  # noqa: E731  (the dodge terms: in their trials)
        table = {
            "distance_to_core": (w.distance_to_core, lambda s: dodging() * R.distance_to_core(
                s["ball_pos_w"], s["pelvis_pos_w"], s["base_lin_vel_w"][:, :2])),
            "station_hold": (w.station_hold, lambda s: standing() * R.station_hold(
                s["pelvis_pos_w"][:, :2], self.home_xy, rc.station_sigma)),
            "stillness_when_safe": (w.stillness_when_safe, lambda s: standing() * R.stillness_when_safe(
                s["throw"], s["base_lin_vel_w"][:, :2])),
            "action_rate_when_safe": (w.action_rate_when_safe, lambda s: standing() * R.action_rate_when_safe(
                s["throw"], self.actions, self.last_actions)),
            "base_height": (w.base_height, lambda s: R.base_height(
                s["pelvis_pos_w"][:, 2], env.base_height_target, rc.base_height_sigma)),
            "angular_stability": (w.angular_stability, lambda s: R.angular_stability(s["base_ang_vel_b"])),
            "fall": (w.fall, lambda s: s["fall"].float()),
            "joint_acceleration": (w.joint_acceleration, lambda s: R.joint_acceleration(
                self.sim.qacc[:, self._jv])),
            "joint_limit": (w.joint_limit, lambda s: R.joint_limit_violation(
                s["joint_pos"], self._soft_lo, self._soft_hi)),
            "action_rate": (w.action_rate, lambda s: R.action_rate(self.actions, self.last_actions)),
            "foot_slip": (w.foot_slip, lambda s: (self.commands.norm(dim=-1) > rc.foot_slip_command) * R.foot_slip(
                self.sim.foot_contact.bool(), self.body_lin_vel_w(self._feet)[..., :2])),
            "self_collision": (w.self_collision, lambda s: R.self_collision(self.sim.self_contacts)),
        }
        if env.home.fraction > 0:  # the walk-home worlds track their command
            table["track_lin_vel"] = (w.track_lin_vel, lambda s: self.home_world * R.track_lin_vel(
                self.commands, rotate_inverse(s["quat"], s["base_lin_vel_w"]), 1.0))
            table["track_ang_vel"] = (w.track_ang_vel, lambda s: self.home_world * R.track_ang_vel(
                self.commands, s["base_ang_vel_b"], math.pi**2))
        if env.walking.fraction > 0:  # the walking worlds track their command outside the trial windows
            wc = env.walk
            tracking = lambda: self.walking_world & ~self.trial_open  # noqa: E731
            table["walk_track_lin_vel"] = (wc.track_lin_vel, lambda s: tracking() * R.track_lin_vel(
                self.commands, rotate_inverse(s["quat"], s["base_lin_vel_w"]), wc.tracking_sigma))
            table["walk_track_ang_vel"] = (wc.track_ang_vel, lambda s: tracking() * R.track_ang_vel(
                self.commands, s["base_ang_vel_b"], wc.tracking_sigma))
        if env.barrier in ("link_cbf", "joint_cbf", "joint_cbf_filter"):  # joint_cbf keeps the Link-CBF row
            table["link_cbf"] = (w.link_cbf, lambda s: self.link_cbf.r_clear)
        if env.barrier in ("joint_cbf", "joint_cbf_filter"):
            table["joint_cbf_correction"] = (w.joint_cbf_correction, lambda s: self.joint_cbf.r_correction)
            table["joint_cbf_buffer"] = (w.joint_cbf_buffer, lambda s: self.joint_cbf.r_buffer)
        # The AMP style row is added by the algorithm (rl/amp.py), not × dt.
        return table

    def _rewards(self, st: dict, throw: torch.Tensor, fall: torch.Tensor) -> torch.Tensor:
        st = dict(st, throw=throw, fall=fall)
        total = torch.zeros(self.num_envs, device=self.device)
        self._step_terms = {}
        for name, (weight, term) in self._reward_terms.items():
            value = weight * term(st) * self.dt
            self.episode_sums[name] += value
            self._step_terms[name] = value.mean()
            total += value
        return total

    def _log(self, hit, fall, fire, nan, done, curve) -> dict[str, torch.Tensor]:
        log = {
            "dodge/hit_rate": hit.float().mean(),
            "dodge/fall_rate": fall.float().mean(),
            "dodge/throws": fire.float().sum(),
            "dodge/ball_in_flight": self.launcher.in_flight.float().mean(),
            "dodge/nan_resets": nan.float().sum(),
        }
        log.update({k: v.float().sum() for k, v in curve.items()})
        n_done = done.float().sum().clamp(min=1.0)
        for name, s in self.episode_sums.items():
            log[f"episode_reward/{name}"] = (s * done).sum() / n_done  # mean over episodes ending now
            log[f"step_reward/{name}"] = self._step_terms[name]
        if self.joint_cbf is not None:
            log["barrier/filter_acting"] = self.joint_cbf.acting.float().mean()
            log["barrier/min_clearance"] = torch.where(self.launcher.in_flight, self.joint_cbf.h_min,
                                                       torch.zeros_like(self.joint_cbf.h_min)).min()
        return log
