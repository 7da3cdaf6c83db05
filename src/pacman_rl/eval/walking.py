"""The walking regime of ``pacman-eval``: seeded throws at a robot that walks on command.

Each world walks on seeded body-frame velocity commands drawn from the walk env's ranges
(``env.walk``), a new one every few seconds (``COMMAND_HOLD_S``); seeded throws (UP and DOWN
alternating) come at seeded moments of the walk, aimed where the walking robot will be when the
ball arrives. Three ways to run it:

- ``two-policy``: a walk policy walks the robot; at each throw the dodge policy takes over at once
  (the deploy loop's ``switch.ModeSwitch`` under the ``throw`` hand-over, with a zero command in its
  observation), and the walk policy takes the robot back once the throw has passed;
- ``single``: one policy (a walking-dodge policy) acts throughout, the command always in its
  observation, and never hands over;
- ``walk``: a walk policy alone and no throws, for its command tracking and falls.

It reports the trials (``trials.TrialLog``: success with its interval, hits, falls, the UP / DOWN
split), the falls outside the trials, and the command-tracking error on the steps between throws.
A fall respawns the robot at the origin and the world walks on; its next throw counts as a
``respawn`` throw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from pacman_rl.envs.dodge import TRIAL_STEPS
from pacman_rl.envs.launcher import Throws
from pacman_rl.envs.walk import command_ranges, walk_commands
from pacman_rl.eval.deployment import deployment_throws, walk_input_dim
from pacman_rl.eval.trials import START_KINDS, PolicyAdapter, Progress, Result, TrialLog, eval_config
from pacman_rl.rotations import rotate_inverse

COMMAND_HOLD_S = (2.0, 4.0)
"""Each command is held this long (uniform), s."""
FIRST_THROW_S = 2.0
"""No throw in a world's first seconds: the robot gets walking first, s."""
WALK_BEFORE_THROW_S = 1.5
"""At least this long of walking between a trial's end and the next throw, s."""
TRACK_SETTLE_S = 0.5
"""Tracking error leaves out this long after a new command, a respawn and a trial's end, s (the
robot needs it to reach a new velocity)."""
MODES = ("two-policy", "single", "walk")


@dataclass
class WalkingPlan:
    """What a walking sweep runs, world by world, all from one seed."""

    commands: torch.Tensor
    """(W, C, 3) body-frame twist commands (vx, vy, ωz), in the order they come."""
    command_steps: torch.Tensor
    """(W, C) the control step at which each command begins (the first at 0)."""
    throw_steps: torch.Tensor
    """(W, R) the control step after which each throw is launched."""
    throws: Throws
    """(W, R) the throws (UP and DOWN alternating), relative to the robot at launch."""

    def command_at(self, step: int) -> torch.Tensor:
        """(W, 3) the command of each world at control step ``step``."""
        k = (self.command_steps <= step).sum(-1) - 1
        return self.commands[torch.arange(self.commands.shape[0]), k]


def walking_plan(worlds: int, steps: int, rounds: int, seed: int, walk_cfg, dt: float) -> WalkingPlan:
    """The seeded commands and throw moments of ``worlds`` worlds over ``steps`` control steps,
    ``rounds`` throws each: every world's time after ``FIRST_THROW_S`` is cut into ``rounds`` equal
    slots, one throw in each at a uniform moment that leaves its trial window and
    ``WALK_BEFORE_THROW_S`` of walking inside the slot."""
    gen = torch.Generator().manual_seed(seed)
    lo_s, hi_s = COMMAND_HOLD_S
    n_cmd = math.ceil(steps * dt / lo_s) + 1
    holds = torch.round((lo_s + (hi_s - lo_s) * torch.rand(worlds, n_cmd, generator=gen)) / dt).long()
    command_steps = torch.cat([torch.zeros(worlds, 1, dtype=torch.long), holds.cumsum(-1)[:, :-1]], dim=-1)
    commands, _ = walk_commands(torch.rand(worlds, n_cmd, 5, generator=gen), command_ranges(walk_cfg), walk_cfg)
    first = round(FIRST_THROW_S / dt)
    gap = round(WALK_BEFORE_THROW_S / dt)
    if rounds > 0:
        slot = (steps - first) // rounds
        if slot <= TRIAL_STEPS + gap:
            need = (first + rounds * (TRIAL_STEPS + gap)) * dt
            raise ValueError(f"walking regime: {rounds} throws per world need at least {need:.1f} s of walking "
                             f"(--seconds), got {steps * dt:.1f}")
        offset = torch.floor(torch.rand(worlds, rounds, generator=gen) * (slot - TRIAL_STEPS - gap)).long()
        throw_steps = first + slot * torch.arange(rounds) + gap + offset
    else:
        throw_steps = torch.zeros(worlds, 0, dtype=torch.long)
    throws = deployment_throws(worlds, max(rounds, 1), seed).index((slice(None), slice(0, rounds)))
    return WalkingPlan(commands, command_steps, throw_steps, throws)


def walking_record(worlds: int, rounds: int, seconds: float, seed: int) -> dict:
    """``throws.json`` of a walking sweep: its plan (commands and their start steps, throw steps,
    throws, world-major), as the benchmark's env config (``base.yaml``: ``env.walk``, control
    step) draws it."""
    from pacman_rl.config import load_config

    cfg = load_config("base.yaml")
    dt = cfg.sim.timestep * cfg.sim.substeps
    plan = walking_plan(worlds, round(seconds / dt), rounds, seed, cfg.env.walk, dt)
    return {"seed": seed, "regime": "walking", "worlds": worlds, "rounds": rounds, "seconds": seconds,
            "commands": plan.commands.tolist(), "command_steps": plan.command_steps.tolist(),
            "throw_steps": plan.throw_steps.tolist(), **plan.throws.as_dict()}


def walking_worlds(throws_n: int, rounds: int) -> int:
    """Worlds of a walking sweep of about ``throws_n`` throws, ``rounds`` per world."""
    return max(1, throws_n // max(rounds, 1))


def run_walking_regime(dodge: PolicyAdapter | None, walk: PolicyAdapter | None, worlds: int, rounds: int = 4,
                       seconds: float = 20.0, device: str = "auto", seed: int = 0,
                       log: list | None = None, overrides=()) -> Result:
    """Run the walking regime (see the module docstring) in ``worlds`` worlds of ``seconds``, with
    ``rounds`` throws each: ``dodge`` and ``walk`` both given: two-policy; ``dodge`` alone: single;
    ``walk`` alone (``rounds`` 0): walk. ``log``: where given, one ``(step, command, base velocity
    (vx, vy, ωz) in the body frame, dodge weight)`` tuple of world 0 is appended per step.
    ``overrides`` (``key=value``) on the benchmark's env config."""
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.switch import ModeSwitch

    if dodge is None and walk is None:
        raise ValueError("walking regime: give a dodge policy (--policy), a walk policy (--walk-policy), or both")
    mode = "two-policy" if dodge is not None and walk is not None else ("single" if dodge is not None else "walk")
    if mode == "walk" and rounds > 0:
        raise ValueError("walking regime: a walk policy alone dodges nothing: give --throws 0 (it measures command "
                         "tracking and falls), or a dodge policy with --policy")
    policy = dodge if dodge is not None else walk
    cfg = eval_config(policy, worlds, device, seed, overrides)
    cfg.env.throws.standing_fraction = 1.0  # no timer throws: the plan fires them
    cfg.env.episode_length_s = 1e6  # a fall respawns; nothing else ends a world's walk
    env = DodgeEnv(cfg, cuda_graph=False)
    env.terminate_on_hit = False
    policy.check_input(env.num_actor_obs)
    walk_dim = walk_input_dim(cfg)
    if walk is not None:
        walk.check_input(walk_dim)
    dev, n, dt = env.device, worlds, env.dt
    steps = round(seconds / dt)
    plan = walking_plan(worlds, steps, rounds, seed, cfg.env.walk, dt)
    throw_steps, throws = plan.throw_steps.to(dev), plan.throws.to(dev)
    trials = TrialLog(n, max(rounds, 1), dev)
    switch = ModeSwitch(n, dt, dev, handover="throw") if mode == "two-policy" else None
    rows = torch.arange(n, device=dev)
    fell_since_throw = torch.zeros(n, dtype=torch.bool, device=dev)
    kinds = torch.tensor([START_KINDS.index("handover" if mode == "two-policy" else "single"),
                          START_KINDS.index("respawn")], device=dev)
    walk_falls = torch.zeros(n, dtype=torch.long, device=dev)
    settle = round(TRACK_SETTLE_S / dt)
    quiet = torch.zeros(n, dtype=torch.long, device=dev)  # steps since a new command, respawn or trial end
    abs_err = torch.zeros(3, device=dev)
    tracked = torch.zeros((), dtype=torch.long, device=dev)
    obs = env.get_observations()["actor"]
    progress = Progress("walking regime", steps)
    previous = None
    for t in range(steps):
        progress(t, " control steps")
        command = plan.command_at(t).to(dev)
        changed = torch.zeros(n, dtype=torch.bool, device=dev) if previous is None else (command != previous).any(-1)
        previous = command
        if mode == "two-policy":
            dodging = switch.weight > 0
            env.commands.copy_(torch.where(dodging.unsqueeze(-1), torch.zeros_like(command), command))
            actions = switch.mix(dodge(obs), walk(obs[:, :walk_dim]))
        else:
            env.commands.copy_(command)
            actions = policy(obs if mode == "single" else obs[:, :walk_dim])
        obs_td, _, done, _ = env.step(actions)
        obs = obs_td["actor"]
        in_trial = trials.open.clone()
        closed = trials.step(env.last_hit, env.last_fall)
        walk_falls += (~in_trial & env.last_fall).long()
        fell_since_throw |= done
        st = env._state()
        vel_b = torch.cat([rotate_inverse(st["quat"], st["base_lin_vel_w"])[:, :2], st["base_ang_vel_b"][:, 2:]], -1)
        quiet = torch.where(changed | done | closed | in_trial, torch.zeros_like(quiet), quiet + 1)
        walking = quiet > settle
        if switch is not None:
            walking &= switch.weight == 0
        abs_err += ((vel_b - command).abs() * walking.unsqueeze(-1)).sum(0)
        tracked += walking.sum()
        if log is not None:
            log.append((t, command[0].tolist(), vel_b[0].tolist(), float(switch.weight[0]) if switch else 0.0))
        if rounds > 0:  # this step's throws, fired between steps: the next step is their first
            k = trials.done.clamp(max=rounds - 1)
            fire = (throw_steps[rows, k] == t) & ~trials.finished & ~trials.open
            if fire.any():
                env.launch(fire, throws.index((rows, k)), lead=True)
                trials.begin(fire, throws.up[rows, k], kinds[fell_since_throw.long()])
                fell_since_throw &= ~fire
        if switch is not None:
            pos = st["pelvis_pos_w"][:, :2]
            switch.teleported(done, pos)
            switch.restart(done)
            switch.update(trials.open, pos, st["yaw"], pos, st["yaw"])
    count = max(int(tracked), 1)
    mae = (abs_err / count).tolist()
    extra = {"mode": mode, "worlds": n, "seconds": seconds, "walk_falls": int(walk_falls.sum()),
             "tracking_mae": {"vx": mae[0], "vy": mae[1], "wz": mae[2]}, "tracked_steps": int(tracked)}
    if rounds == 0:
        return Result(policy.spec, "walking", [], [], extra)
    result = trials.result(policy.spec, "walking", extra)
    k = trials.done  # throws whose trial ran (the plan can end before the last one's window closes)
    ran = (torch.arange(rounds, device=dev).unsqueeze(0) < k.unsqueeze(1)).flatten().cpu().tolist()
    keep = lambda xs: [x for x, r in zip(xs, ran) if r]  # noqa: E731
    return Result(result.policy, "walking", keep(result.hits), keep(result.falls), extra, up=keep(result.up),
                  starts=keep(result.starts))
