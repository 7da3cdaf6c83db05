"""The deployment regime of ``pacman-eval`` (SPEC §10): a walk policy keeps the robot at its
station between throws, the dodge policy takes each throw.

Owns the protocol (the seeded (worlds, rounds) throw plan alternating UP and DOWN, the walk back,
the hold at the station, the hand-over through the deploy loop's ``switch.ModeSwitch``) and the
record of how each throw began: a ``handover`` from the walk policy, or a ``respawn`` (the robot
just put at its station: a world's first throw, or the one after a fall), so the hand-over figure
is not flattered by clean respawn stands. The trial bookkeeping is ``trials.TrialLog``'s.
"""

from __future__ import annotations

from dataclasses import fields as dc_fields

import torch

from pacman_rl.config import ThrowCfg
from pacman_rl.contract import PROPRIO_TERMS
from pacman_rl.envs.dodge import TRIAL_STEPS
from pacman_rl.envs.launcher import Throws, sample_frontal
from pacman_rl.eval.trials import START_KINDS, PolicyAdapter, Progress, Result, TrialLog, eval_config

WALK_MAX_STEPS = 250
"""Deployment regime: at most 5 s of walking back to the station between throws."""
SETTLE_DEPLOY_STEPS = 50
"""Deployment regime: 1 s at the station before each throw (``throw``: the walk policy holding a
zero command; ``station``: the dodge policy standing)."""


def deployment_throws(worlds: int, rounds: int, seed: int) -> Throws:
    """(worlds, rounds) throws alternating UP and DOWN, from ``seed``."""
    gen = torch.Generator().manual_seed(seed)
    n = worlds * ((rounds + 1) // 2)
    up = sample_frontal(n, ThrowCfg(up_fraction=1.0), gen)
    down = sample_frontal(n, ThrowCfg(up_fraction=0.0), gen)
    k = torch.arange(worlds * rounds).reshape(worlds, rounds)
    half = (k // 2).clamp(max=n - 1)
    pick = lambda a, b: torch.where((k % 2 == 0).reshape(*k.shape, *([1] * (a.dim() - 1))), a[half], b[half])  # noqa: E731
    return Throws(**{f.name: pick(getattr(up, f.name), getattr(down, f.name)) for f in dc_fields(Throws)})


def deployment_worlds(throws_n: int, rounds: int) -> int:
    """Worlds of a deployment sweep of about ``throws_n`` throws, ``rounds`` per world."""
    return max(1, throws_n // rounds)


def walk_input_dim(cfg) -> int:
    """Inputs of a walk policy: the proprioceptive history that leads every actor layout."""
    return cfg.env.history * sum(d for _, d in PROPRIO_TERMS)


def run_deployment_regime(dodge: PolicyAdapter, walk: PolicyAdapter, worlds: int, rounds: int = 12,
                          device: str = "auto", seed: int = 0, walk_max_steps: int = WALK_MAX_STEPS,
                          log: list | None = None, handover: str = "throw", overrides=()) -> Result:
    """SPEC §10 deployment protocol: per world, ``rounds`` throws alternating UP/DOWN, each with a
    120-step trial, the walk ↔ dodge switch of the deploy loop (``switch.ModeSwitch``) deciding who
    acts: the throw has passed 0.5 s after the trial window, then the walk policy walks the robot
    back to its station under the go-to controller (at most 5 s), then 1 s at the station, then the
    next throw. ``handover`` (``switch.HANDOVERS``): ``throw`` (the paper's): the walk policy holds
    a zero command for that 1 s and the dodge policy takes over at the throw's step, no blend;
    ``station``: the dodge policy takes over at the station (0.5 s blend) and stands for that 1 s.
    A hit does not end the episode; a fall respawns the robot at its station, and the throw after
    it is a ``respawn`` throw (as is each world's first), the others ``handover`` throws. On the
    estimator's ball (``dodge.ball_source`` ``estimator``) the switch decides from the estimate, as
    the robot's would: a throw is live while ``switch.live_track`` of the head camera's estimate
    says so (the walk policy keeps the robot until then), else the trial window is. Trial
    outcomes per throw; falls outside trials counted apart (``recovery_falls``). ``log``: where
    given, one ``(ball_live, pos_xy, yaw, mode, acted)`` tuple of world 0 is appended per step: the
    switch's inputs and output, and the dodge policy's weight in the executed action. ``overrides``
    (``key=value``) on the benchmark's env config."""
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.switch import DODGE, PASSED_S, WALK, ModeSwitch, live_track

    cfg = eval_config(dodge, worlds, device, seed, overrides)
    cfg.env.throws.standing_fraction = 1.0  # no timer throws: the protocol fires them
    cfg.env.episode_length_s = 1e6
    env = DodgeEnv(cfg, cuda_graph=False)
    env.terminate_on_hit = False
    dodge.check_input(env.num_actor_obs)
    walk_dim = walk_input_dim(cfg)
    walk.check_input(walk_dim)
    dev, n = env.device, worlds
    plan = deployment_throws(worlds, rounds, seed).to(dev)
    SETTLE, TRIAL, BETWEEN, DONE = 0, 1, 2, 3
    phase = torch.full((n,), SETTLE, device=dev)  # the first throw starts from a clean stand
    timer = torch.zeros(n, dtype=torch.long, device=dev)
    walked = torch.zeros(n, dtype=torch.long, device=dev)
    switch = ModeSwitch(n, env.dt, dev, handover=handover)
    throw = handover == "throw"
    trials = TrialLog(n, rounds, dev)
    spawned = torch.ones(n, dtype=torch.bool, device=dev)
    """(N,) put at the station in the default stand since the last throw (the start, or a fall)."""
    kinds = torch.tensor([START_KINDS.index("handover"), START_KINDS.index("respawn")], device=dev)
    recovery_falls = torch.zeros(n, dtype=torch.long, device=dev)
    home_xy, home_yaw = env.home_xy.clone(), torch.zeros(n, device=dev)
    rows = torch.arange(n, device=dev)
    obs = env.get_observations()["actor"]
    st = env._state()
    on_estimate = dodge.ball_source == "estimator"

    def ball_live() -> torch.Tensor:
        """(N,) what the switch sees as a live throw: the trial window, or on the estimator's ball
        the estimate's live track (``switch.live_track``, the tracker's thresholds)."""
        if not on_estimate:
            return phase == TRIAL
        est, tc = env.ball_source.estimate, cfg.env.tracker
        camera = env.sim.cam_xpos[:, env.sim.index.camera]
        return live_track(est.pos_w, est.vel_w, est.valid, camera, tc.min_closing_speed, tc.min_height,
                          cfg.env.estimator.floor_height)

    switch.update(ball_live(), st["pelvis_pos_w"][:, :2], st["yaw"], home_xy, home_yaw)
    max_steps = rounds * (walk_max_steps + SETTLE_DEPLOY_STEPS + TRIAL_STEPS + 30) + 10
    progress = Progress("deployment regime", n * rounds)
    for _ in range(max_steps):
        if (phase == DONE).all():
            break
        progress(int(trials.done.sum()), " throws")
        env.commands.copy_(switch.command(st["pelvis_pos_w"][:, :2], st["yaw"], home_xy, home_yaw))
        actions = switch.mix(dodge(obs), walk(obs[:, :walk_dim]))
        trials.acting(switch.weight > 0)
        if log is not None:
            log.append((bool(phase[0] == TRIAL), st["pelvis_pos_w"][0, :2].tolist(), float(st["yaw"][0]),
                        int(switch.mode[0]), float(switch.weight[0])))
        obs_td, _, done, _ = env.step(actions)
        obs = obs_td["actor"]
        timer += 1
        in_trial = phase == TRIAL
        trial_over = trials.step(env.last_hit, env.last_fall)
        # a fall ends the world's episode (respawn), so each fall flag is one fall (rewards.fall_onset)
        recovery_falls += (~in_trial & (phase != DONE) & env.last_fall).long()
        spawned |= done
        st = env._state()
        pos = st["pelvis_pos_w"][:, :2]
        walked += (switch.mode == WALK).long()
        settle_over = (phase == SETTLE) & (timer >= SETTLE_DEPLOY_STEPS)
        if throw:  # back at the station (or out of walking time): the walk policy's 1 s hold begins
            between_over = (phase == BETWEEN) & (switch.mode == WALK) & (switch.arrived | (walked >= walk_max_steps))
        else:
            between_over = (phase == BETWEEN) & (switch.mode == DODGE) & (switch.since_ball >= PASSED_S - 1e-9)
        if settle_over.any():  # the throw, fired between steps: the next step is its first (the dodge policy
            # acts on it from the observation of the step before, which shows no ball yet: as the paper's
            # protocol switches policies at the step it injects the throw)
            k = trials.done.clamp(max=rounds - 1)
            env.launch(settle_over, plan.index((rows, k)))
            trials.begin(settle_over, plan.up[rows, k], kinds[spawned.long()])
            spawned &= ~settle_over
        finished = trial_over & trials.finished
        new_phase = torch.where(settle_over, TRIAL, phase)
        new_phase = torch.where(trial_over, BETWEEN, new_phase)
        new_phase = torch.where(between_over, SETTLE, new_phase)
        new_phase = torch.where(finished, DONE, new_phase)
        respawned = done & (new_phase == BETWEEN)  # a fall between throws: back at the station
        new_phase = torch.where(respawned, SETTLE, new_phase)
        timer = torch.where(new_phase != phase, torch.zeros_like(timer), timer)
        walked = torch.where(new_phase != phase, torch.zeros_like(walked), walked)
        phase = new_phase
        # the switch decides who acts at the next step, from the state reached and the ball: under
        # ``throw`` the step a throw is fired is the dodge policy's first
        switch.teleported(done, pos)
        switch.restart(done)  # respawned at the station: under the policy that holds it
        switch.update(ball_live(), pos, st["yaw"], home_xy, home_yaw)
        if throw:  # out of walking time, or respawned: the hold at the station begins regardless
            switch.arrived |= (phase == SETTLE) & (switch.mode == WALK)
        else:
            switch.force((switch.mode == WALK) & (walked >= walk_max_steps), DODGE)  # at most 5 s of walking
    return trials.result(dodge.spec, "deployment", takeover=True,
                         extra={"recovery_falls": int(recovery_falls.sum()), "handover": handover, "dt": env.dt})
