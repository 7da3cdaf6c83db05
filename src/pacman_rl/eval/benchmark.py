"""``pacman-eval``: the controlled dodge benchmark (SPEC §10) with seeded throws.

Owns the throw set of a sweep (drawn from a seed, saved with the results, identical for every
policy), the reset regime (one throw per world from a clean stand: settle, inject, latch the first
hit or fall within the trial window), the policy adapters (``statue``: the frozen default pose;
``zero``: zero action; any TorchScript ``policy.pt`` with its ``policy.json``), the success rate
with its Wilson interval, and the result files. The environment does the physics.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import torch

from pacman_rl.config import Config, load_config
from pacman_rl.contract import PROPRIO_TERMS, check_policy, load_policy, trained_with
from pacman_rl.envs.dodge import TRIAL_STEPS
from pacman_rl.envs.launcher import Throws, seeded_throws
from pacman_rl.estimator import check_reads_ball

SETTLE_STEPS = 20
"""Control steps of standing before the throw (≥ 19 so the 18-steps-back depth frame is real)."""


class Progress:
    """A progress line at most every ``every_s`` seconds: ``label``, done / total and an ETA."""

    every_s = 10.0

    def __init__(self, label: str, total: int):
        import time

        self.label, self.total, self.clock = label, total, time.monotonic
        self.start = self.shown = self.clock()

    def __call__(self, done: int, what: str = "") -> None:
        now = self.clock()
        if now - self.shown < self.every_s or done >= self.total:
            return
        self.shown = now
        eta = (now - self.start) / max(done, 1) * (self.total - done)
        print(f"  {self.label}: {done}/{self.total}{what}, ETA {eta:.0f} s", flush=True)


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion, as fractions."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class Result:
    """Outcomes of one policy on one throw set: per throw hit / fall / success."""

    policy: str
    regime: str
    hits: list[bool]
    falls: list[bool]
    extra: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.hits)

    @property
    def successes(self) -> int:
        return sum(not (h or f) for h, f in zip(self.hits, self.falls))

    def summary(self) -> str:
        lo, hi = wilson_interval(self.successes, self.n)
        rate = 100.0 * self.successes / max(self.n, 1)
        return (f"success {self.successes}/{self.n} = {rate:.1f}% [{100 * lo:.1f}, {100 * hi:.1f}] "
                f"falls {sum(self.falls)}")


BALL_SOURCES = ("truth", "estimator")
"""``env.ball_source`` values: the simulator's ground truth, or the estimate from the head camera."""
GIMBAL_AIMS = ("oracle", "tracker")
"""``env.gimbal_aim`` values: the true ball, or the estimate from the gimbal camera's own depth."""


class PolicyAdapter:
    """Maps the env's actor observation to actions: statue, zero, or a TorchScript export."""

    def __init__(self, spec: str, perception: str | None = None, barrier_filter: bool = False,
                 ball_source: str | None = None, gimbal_aim: str | None = None):
        self.spec = spec
        self.module = None
        self.meta: dict = {}
        if spec not in ("statue", "zero"):
            self.module, self.meta = load_policy(spec)
        self.perception = perception or self.meta.get("perception", "state")
        self.barrier_filter = barrier_filter
        ball_source = ball_source or trained_with(self.meta, "ball_source", "truth")  # default: as trained
        gimbal_aim = gimbal_aim or (trained_with(self.meta, "gimbal_aim", "oracle") if self.perception == "gimbal"
                                    else "oracle")
        if gimbal_aim not in GIMBAL_AIMS:
            raise ValueError(f"gimbal aim {gimbal_aim!r}: expected one of {', '.join(GIMBAL_AIMS)}")
        if gimbal_aim == "tracker" and self.perception != "gimbal":
            raise ValueError(f"--gimbal-aim tracker points a gimbal: this {self.perception} policy has none")
        self.gimbal_aim = gimbal_aim
        """What points the gimbal (``env.gimbal_aim``; ``oracle`` for the other perceptions)."""
        if ball_source not in BALL_SOURCES:
            raise ValueError(f"ball source {ball_source!r}: expected one of {', '.join(BALL_SOURCES)}")
        check_reads_ball(self.perception, ball_source, barrier_filter, "--barrier-filter")
        self.ball_source = ball_source
        """Where the state oracle's ball terms and the +filter's ball come from (``env.ball_source``)."""
        self.freeze = spec == "statue"

    def check_input(self, obs_dim: int) -> None:
        """One-line error when the module does not take the observation or give 29 actions."""
        if self.module is not None:
            check_policy(self.module, obs_dim, self.spec, f"{self.perception} observation")

    def __call__(self, actor_obs: torch.Tensor) -> torch.Tensor:
        if self.module is None:
            return torch.zeros(actor_obs.shape[0], 29, device=actor_obs.device)
        with torch.no_grad():
            return self.module(actor_obs.cpu()).to(actor_obs.device)


def eval_config(policy: PolicyAdapter, num_envs: int, device: str, seed: int, overrides=()) -> Config:
    """The benchmark's env config: clean stands (default pose, no joint noise, heading 0, zero
    command), no ball-free or walk-home worlds, no randomisation of physics, sensors or camera,
    the policy's perception, the filter when asked, the policy's ball source (the estimator's
    input keeps the training's depth noise: ``env.estimator.input_noise``), then ``overrides``
    (``key=value``). Deterministic for a given policy and seed."""
    return load_config("base.yaml", [
        f"device={device}", f"seed={seed}", f"env.num_envs={num_envs}", f"env.perception={policy.perception}",
        f"env.barrier={'joint_cbf_filter' if policy.barrier_filter else 'none'}",
        f"env.ball_source={policy.ball_source}", f"env.gimbal_aim={policy.gimbal_aim}",
        "env.reset_joint_noise=0.0", "env.reset_yaw=false", "env.throws.standing_fraction=0.0",
        "env.camera.randomize=false", "env.randomization.enabled=false", "env.reference_init=0.0",
        "env.home.fraction=0.0", "env.handover.fraction=0.0", "env.episode_length_s=30.0", *overrides,
    ])


def run_reset_regime(policy: PolicyAdapter, throws: Throws, device: str = "auto", num_envs: int | None = None,
                     seed: int = 0, on_step=None) -> Result:
    """One throw per world from a clean stand; ``num_envs`` worlds at a time (default: all throws)."""
    from pacman_rl.envs.dodge import DodgeEnv

    n = len(throws)
    batch = min(num_envs or n, n)
    hits, falls = [], []
    env = None
    steps = SETTLE_STEPS + TRIAL_STEPS + 2
    progress = Progress("reset regime", n * steps)
    for start in range(0, n, batch):
        idx = torch.arange(start, min(start + batch, n))
        if env is None or len(idx) != env.num_envs:
            env = DodgeEnv(eval_config(policy, len(idx), device, seed), freeze_robot=policy.freeze)
            policy.check_input(env.num_actor_obs)
        part = throws.index(idx.unsqueeze(1))
        env.set_throw_schedule(part, torch.full((len(idx), 1), SETTLE_STEPS * env.dt))
        obs = env.reset_all()["actor"]
        hit = torch.zeros(env.num_envs, dtype=torch.bool, device=env.device)
        fell = torch.zeros_like(hit)
        launched_at = torch.full((env.num_envs,), -1, device=env.device)
        for step in range(SETTLE_STEPS + TRIAL_STEPS + 2):
            obs_td, _, _, _ = env.step(policy(obs))
            obs = obs_td["actor"]
            open_ = ~hit & ~fell
            launched_at = torch.where(open_ & (launched_at < 0) & env.launcher.launched, step, launched_at)
            # a fall latches from the first step (a robot that collapses while settling has failed);
            # a hit counts within the trial window of the world's throw
            in_window = (launched_at < 0) | (step - launched_at < TRIAL_STEPS)
            hit |= open_ & in_window & (launched_at >= 0) & env.last_hit
            fell |= open_ & in_window & env.last_fall & ~env.last_hit
            if on_step is not None:
                on_step(env, step)
            progress(start * steps + (step + 1) * len(idx),
                     f" world-steps (throws {start + 1}–{start + len(idx)} of {n})")
        hits += hit.cpu().tolist()
        falls += fell.cpu().tolist()
    return Result(policy.spec, "reset", hits, falls)


WALK_MAX_STEPS = 250
"""Deployment regime: at most 5 s of walking back to the station between throws."""
SETTLE_DEPLOY_STEPS = 50
"""Deployment regime: 1 s at the station before each throw (``throw``: the walk policy holding a
zero command; ``station``: the dodge policy standing)."""


def deployment_throws(worlds: int, rounds: int, seed: int) -> Throws:
    """(worlds, rounds) throws alternating UP and DOWN, from ``seed``."""
    from pacman_rl.config import ThrowCfg
    from pacman_rl.envs.launcher import sample_frontal

    gen = torch.Generator().manual_seed(seed)
    n = worlds * ((rounds + 1) // 2)
    up = sample_frontal(n, ThrowCfg(up_fraction=1.0), gen)
    down = sample_frontal(n, ThrowCfg(up_fraction=0.0), gen)
    k = torch.arange(worlds * rounds).reshape(worlds, rounds)
    half = (k // 2).clamp(max=n - 1)
    pick = lambda a, b: torch.where((k % 2 == 0).reshape(*k.shape, *([1] * (a.dim() - 1))), a[half], b[half])  # noqa: E731
    from dataclasses import fields as dc_fields

    return Throws(**{f.name: pick(getattr(up, f.name), getattr(down, f.name)) for f in dc_fields(Throws)})


def deployment_worlds(throws_n: int, rounds: int) -> int:
    """Worlds of a deployment sweep of about ``throws_n`` throws, ``rounds`` per world."""
    return max(1, throws_n // rounds)


def throws_record(regime: str, throws_n: int, seed: int, rounds: int = 12) -> dict:
    """``throws.json``: the throws a regime's sweep of ``throws_n`` throws runs (the deployment
    regime's as (worlds, rounds) lists, world-major, UP and DOWN alternating)."""
    if regime == "deployment":
        worlds = deployment_worlds(throws_n, rounds)
        return {"seed": seed, "regime": regime, "worlds": worlds, "rounds": rounds,
                **deployment_throws(worlds, rounds, seed).as_dict()}
    return {"seed": seed, "regime": regime, **seeded_throws(throws_n, seed).as_dict()}


def run_deployment_regime(dodge: PolicyAdapter, walk: PolicyAdapter, worlds: int, rounds: int = 12,
                          device: str = "auto", seed: int = 0, walk_max_steps: int = WALK_MAX_STEPS,
                          log: list | None = None, handover: str = "throw") -> Result:
    """SPEC §10 deployment protocol: per world, ``rounds`` throws alternating UP/DOWN, each with a
    120-step trial, the walk ↔ dodge switch of the deploy loop (``switch.ModeSwitch``) deciding who
    acts: the throw has passed 0.5 s after the trial window, then the walk policy walks the robot
    back to its station under the go-to controller (at most 5 s), then 1 s at the station, then the
    next throw. ``handover`` (``switch.HANDOVERS``): ``throw`` (the paper's): the walk policy holds
    a zero command for that 1 s and the dodge policy takes over at the throw's step, no blend;
    ``station``: the dodge policy takes over at the station (0.5 s blend) and stands for that 1 s.
    A hit does not end the episode; a fall respawns the robot at its station. Trial outcomes per
    throw; falls outside trials counted apart. ``log``: where given, one ``(ball_live, pos_xy, yaw,
    mode, acted)`` tuple of world 0 is appended per step: the switch's inputs and output, and the
    dodge policy's weight in the executed action."""
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.switch import DODGE, PASSED_S, WALK, ModeSwitch

    cfg = eval_config(dodge, worlds, device, seed)
    cfg.env.throws.standing_fraction = 1.0  # no timer throws: the protocol fires them
    cfg.env.episode_length_s = 1e6
    env = DodgeEnv(cfg, cuda_graph=False)
    env.terminate_on_hit = False
    dodge.check_input(env.num_actor_obs)
    walk_dim = cfg.env.history * sum(d for _, d in PROPRIO_TERMS)  # the walk policy's inputs lead every layout
    walk.check_input(walk_dim)
    dev, n = env.device, worlds
    plan = deployment_throws(worlds, rounds, seed).to(dev)
    SETTLE, TRIAL, BETWEEN, DONE = 0, 1, 2, 3
    phase = torch.full((n,), SETTLE, device=dev)  # the first throw starts from a clean stand
    timer = torch.zeros(n, dtype=torch.long, device=dev)
    walked = torch.zeros(n, dtype=torch.long, device=dev)
    switch = ModeSwitch(n, env.dt, dev, handover=handover)
    throw = handover == "throw"
    round_ = torch.zeros(n, dtype=torch.long, device=dev)
    hit_log = torch.zeros(n, rounds, dtype=torch.bool, device=dev)
    fall_log = torch.zeros_like(hit_log)
    recovery_falls = torch.zeros(n, dtype=torch.long, device=dev)
    home_xy, home_yaw = env.home_xy.clone(), torch.zeros(n, device=dev)
    rows = torch.arange(n, device=dev)
    obs = env.get_observations()["actor"]
    st = env._state()
    switch.update(phase == TRIAL, st["pelvis_pos_w"][:, :2], st["yaw"], home_xy, home_yaw)
    max_steps = rounds * (walk_max_steps + SETTLE_DEPLOY_STEPS + TRIAL_STEPS + 30) + 10
    progress = Progress("deployment regime", n * rounds)
    for _ in range(max_steps):
        if (phase == DONE).all():
            break
        progress(int(round_.sum()), " throws")
        env.commands.copy_(switch.command(st["pelvis_pos_w"][:, :2], st["yaw"], home_xy, home_yaw))
        actions = switch.mix(dodge(obs), walk(obs[:, :walk_dim]))
        if log is not None:
            log.append((bool(phase[0] == TRIAL), st["pelvis_pos_w"][0, :2].tolist(), float(st["yaw"][0]),
                        int(switch.mode[0]), float(switch.weight[0])))
        obs_td, _, done, _ = env.step(actions)
        obs = obs_td["actor"]
        timer += 1
        k = round_.clamp(max=rounds - 1)
        in_trial = phase == TRIAL
        hit_log[rows, k] |= in_trial & env.last_hit
        fall_log[rows, k] |= in_trial & env.last_fall
        # a fall ends the world's episode (respawn), so each fall flag is one fall (rewards.fall_onset)
        recovery_falls += (~in_trial & (phase != DONE) & env.last_fall).long()
        st = env._state()
        pos = st["pelvis_pos_w"][:, :2]
        walked += (switch.mode == WALK).long()
        settle_over = (phase == SETTLE) & (timer >= SETTLE_DEPLOY_STEPS)
        trial_over = in_trial & ((timer >= TRIAL_STEPS) | fall_log[rows, k])
        if throw:  # back at the station (or out of walking time): the walk policy's 1 s hold begins
            between_over = (phase == BETWEEN) & (switch.mode == WALK) & (switch.arrived | (walked >= walk_max_steps))
        else:
            between_over = (phase == BETWEEN) & (switch.mode == DODGE) & (switch.since_ball >= PASSED_S - 1e-9)
        if settle_over.any():  # the throw, fired between steps: the next step is its first (the dodge policy
            # acts on it from the observation of the step before, which shows no ball yet: as the paper's
            # protocol switches policies at the step it injects the throw)
            env.launch(settle_over, plan.index((rows, k)))
        round_ += trial_over.long()
        finished = trial_over & (round_ >= rounds)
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
        switch.update(phase == TRIAL, pos, st["yaw"], home_xy, home_yaw)
        if throw:  # out of walking time, or respawned: the hold at the station begins regardless
            switch.arrived |= (phase == SETTLE) & (switch.mode == WALK)
        else:
            switch.force((switch.mode == WALK) & (walked >= walk_max_steps), DODGE)  # at most 5 s of walking
    hits = hit_log.flatten().cpu().tolist()
    falls = (fall_log & ~hit_log).flatten().cpu().tolist()
    return Result(dodge.spec, "deployment", hits, falls,
                  extra={"recovery_falls": int(recovery_falls.sum()), "handover": handover})


def evaluate(policy_spec: str, throws_n: int = 100, seed: int = 0, regime: str = "reset", device: str = "auto",
             num_envs: int | None = None, out: str | None = None, perception: str | None = None,
             barrier_filter: bool = False, walk_policy: str | None = None, rounds: int = 12,
             record: str | None = None, record_throws: int = 4, ball_source: str | None = None,
             handover: str = "throw", gimbal_aim: str | None = None) -> Result:
    """One policy on ``throws_n`` seeded throws; ``ball_source`` and ``gimbal_aim`` default to
    what the policy was trained with (``policy.json``), else truth and the oracle."""
    if num_envs is not None and num_envs < 1:
        raise ValueError(f"--num-envs must be ≥ 1, got {num_envs}")
    policy = PolicyAdapter(policy_spec, perception, barrier_filter, ball_source, gimbal_aim)
    throws = seeded_throws(throws_n, seed)
    if regime == "deployment":
        if walk_policy is None:
            raise ValueError("--regime deployment needs --walk-policy (an export of configs/walk.yaml)")
        result = run_deployment_regime(policy, PolicyAdapter(walk_policy, "none"), deployment_worlds(throws_n, rounds),
                                       rounds, device, seed, handover=handover)
    else:
        from pacman_rl.viz.record import ClearanceTrace, RerunRecorder, chain

        trace = ClearanceTrace() if out else None
        recorder = None
        if record:
            from pacman_rl.sim.scene import build_model

            recorder = RerunRecorder(record, list(range(min(record_throws, throws_n))),
                                     build_model(gimbal=policy.perception == "gimbal"))
        result = run_reset_regime(policy, throws, device, num_envs, seed, on_step=chain(trace, recorder))
        if trace is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            trace.plot(Path(out) / "barrier_trace.png", result.hits[: len(trace.rows[0])], 0.02,
                       f"{policy_spec}: min clearance per throw (red: hit)")
    if out:
        out_dir = Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "throws.json").write_text(json.dumps(throws_record(regime, throws_n, seed, rounds)))
        payload = {"policy": policy_spec, "regime": regime, "seed": seed, "throws": result.n,
                   "perception": policy.perception,
                   "barrier_filter": barrier_filter, "ball_source": policy.ball_source,
                   "gimbal_aim": policy.gimbal_aim if policy.perception == "gimbal" else None,
                   **({"handover": handover, "walk_policy": walk_policy,
                       "recovery_falls": result.extra.get("recovery_falls", 0)} if regime == "deployment" else {}),
                   "hits": result.hits,
                   "falls": result.falls, "summary": result.summary()}
        tmp = out_dir / "result.json.tmp"
        tmp.write_text(json.dumps(payload, indent=1))
        tmp.replace(out_dir / "result.json")
    return result


# ---------------------------------------------------------------------------- the grid

PAPER = {  # SPEC §10, success % (fall % was 0 everywhere)
    ("reset", "state"): (98, 88, 96, 99), ("reset", "fixed_camera"): (86, 90, 83, 97),
    ("reset", "gimbal"): (96, 95, 91, 97), ("deployment", "state"): (96, 93, 95, 98),
    ("deployment", "fixed_camera"): (86, 89, 76, 90), ("deployment", "gimbal"): (92, 94, 90, 95),
}
BARRIER_COLUMNS = ("none", "link_cbf", "joint_cbf", "joint_cbf_filter", "joint_cbf_filter_estimate")
"""The grid's columns: each barrier mode, and the +filter twice: with the true ball and with the
estimate from the head camera (as the robot would run it)."""
COLUMN_LABELS = {"joint_cbf_filter": "+filter", "joint_cbf_filter_estimate": "+filter (estimate)"}
PAPER_COLUMN = {"none": 0, "link_cbf": 1, "joint_cbf": 2, "joint_cbf_filter": 3, "joint_cbf_filter_estimate": 3}
"""Column → the paper's value it is compared with (both +filter columns with the paper's +filter)."""
PERCEPTIONS = ("state", "fixed_camera", "gimbal")
ROWS = {"state": "state", "state_estimated": "state", "fixed_camera": "fixed_camera", "gimbal": "gimbal",
        "gimbal_tracker": "gimbal"}
"""The grid's rows → their perception: the paper's three, and the cells that need nothing the robot
lacks: a state cell trained on the estimate (``env.ball_source=estimator``) and a gimbal cell aimed
by the tracker (``env.gimbal_aim=tracker``), each compared with the paper's row of its perception."""
ROW_LABELS = {"state_estimated": "state (estimated)", "gimbal_tracker": "gimbal (tracker)"}


def cell_row(perception: str, ball_source: str = "truth", gimbal_aim: str = "oracle") -> str:
    """The grid row of a cell trained with ``perception``, ``ball_source`` and ``gimbal_aim``."""
    if perception == "state" and ball_source == "estimator":
        return "state_estimated"
    if perception == "gimbal" and gimbal_aim == "tracker":
        return "gimbal_tracker"
    return perception


def grid_column(barrier: str, ball_source: str = "truth") -> str:
    """The grid column of a row of results: its barrier mode, the +filter split by its ball."""
    return "joint_cbf_filter_estimate" if barrier == "joint_cbf_filter" and ball_source == "estimator" else barrier


def find_cells(runs_dir: str | Path) -> dict[tuple[str, str], Path]:
    """Latest export of every (barrier, row) training cell under ``runs_dir`` (row: ``cell_row`` of
    the perception, ball source and gimbal aim its ``policy.json`` records)."""
    cells: dict[tuple[str, str], tuple[float, Path]] = {}
    for meta_path in Path(runs_dir).rglob("export/policy.json"):
        meta = json.loads(meta_path.read_text())
        perception = meta.get("perception", "state")
        if perception not in PERCEPTIONS:
            continue
        key = (meta.get("barrier", "none"), cell_row(perception, trained_with(meta, "ball_source", "truth"),
                                                     trained_with(meta, "gimbal_aim", "oracle")))
        mtime = meta_path.stat().st_mtime
        if key not in cells or mtime > cells[key][0]:
            cells[key] = (mtime, meta_path.with_name("policy.pt"))
    if not cells:
        raise FileNotFoundError(f"no exported policies (export/policy.json) under {runs_dir}")
    return {k: v[1] for k, v in cells.items()}


def find_walk_policy(runs_dir: str | Path) -> Path | None:
    """Latest export of a walk policy (perception ``none``) under ``runs_dir``."""
    found = [(p.stat().st_mtime, p) for p in Path(runs_dir).rglob("export/policy.json")
             if json.loads(p.read_text()).get("perception") == "none"]
    return max(found)[1].with_name("policy.pt") if found else None


def run_grid(runs_dir: str | Path, out: str | Path, throws_n: int = 100, seed: int = 0, device: str = "auto",
             num_envs: int | None = None, regimes=("reset", "deployment"), rounds: int = 12,
             jobs: int = 1, ball_source: str = "truth", handover: str = "throw",
             walk_policy: str | Path | None = None) -> list[dict]:
    """Every cell (and +filter from each joint_cbf cell) in each regime → results.csv, results.md, plot.

    The deployment regime needs a walk policy (configs/walk.yaml): ``walk_policy`` (an export), else
    the latest export of one under ``runs_dir``; every deployment row records which.
    ``jobs`` > 1 evaluates that many entries at once in worker processes (same rows, same order).
    Each cell runs as it was trained (its ball source, its gimbal aim); ``ball_source`` applies to
    the entries of the cells trained on the truth that read the ball (state cells, +filter
    entries); the camera cells without the filter read no ball and run as they are (each row
    records its source). A joint_cbf cell's +filter runs twice, with the true ball and with the
    estimate (``joint_cbf_filter_estimate``), unless both read the estimate anyway.
    The input is checked before anything runs, and ``out`` is written only once every row is in,
    so a grid that fails leaves nothing behind. ``handover``: the deployment regime's
    (``switch.HANDOVERS``), recorded in every deployment row."""
    if not Path(runs_dir).is_dir():
        raise FileNotFoundError(f"no such folder: {runs_dir} (--grid takes the folder that holds the training runs)")
    cells = find_cells(runs_dir)
    walk_path = find_walk_policy(runs_dir) if walk_policy is None else Path(walk_policy)
    if walk_policy is not None and not walk_path.exists():
        raise FileNotFoundError(f"--walk-policy {walk_policy}: no such file or folder (an export of configs/walk.yaml)")
    if "deployment" in regimes and walk_path is None:
        raise FileNotFoundError(f"no walk policy export (perception 'none') under {runs_dir}: the deployment regime "
                                f"needs one (pacman-train --config walk.yaml --run-dir {Path(runs_dir) / 'walk'}, or "
                                "--walk-policy DIR), or evaluate the reset regime only (--regime reset)")
    throws = seeded_throws(throws_n, seed)
    entries = []
    for (barrier, row), path in sorted(cells.items()):
        perception = ROWS[row]
        own = "estimator" if row == "state_estimated" else ball_source  # what the cell's ball reads
        variants = [(barrier, False, own if perception == "state" else "truth")]
        if barrier == "joint_cbf":
            variants.append(("joint_cbf_filter", True, own))
            if own != "estimator":  # the +filter as the robot would run it: on the estimate
                variants.append(("joint_cbf_filter", True, "estimator"))
        for column, use_filter, source in variants:
            for regime in regimes:
                entries.append(dict(regime=regime, perception=perception, row=row, barrier=column, policy=str(path),
                                    use_filter=use_filter, ball_source=source,
                                    gimbal_aim="tracker" if row == "gimbal_tracker" else "oracle"))
    for i, entry in enumerate(entries):
        entry["label"] = f"grid entry {i + 1}/{len(entries)}"
    run = functools.partial(_grid_entry, throws=throws, seed=seed, device=device, num_envs=num_envs,
                            rounds=rounds, walk_path=str(walk_path) if walk_path else None, handover=handover)
    if jobs > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_grid_worker_init, initargs=(jobs,)) as pool:
            rows = list(pool.map(run, entries))
    else:
        rows = [run(entry) for entry in entries]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "throws.json").write_text(json.dumps(throws_record("reset", throws_n, seed)))
    if "deployment" in regimes:
        (out / "deployment_throws.json").write_text(json.dumps(throws_record("deployment", throws_n, seed, rounds)))
    _write_csv(rows, out / "results.csv")
    (out / "results.md").write_text(results_markdown(rows, throws_n, seed))
    plot_success_vs_observability(rows, out / "success_vs_observability.png")
    return rows


def _grid_worker_init(jobs: int) -> None:
    import os

    torch.set_num_threads(max(1, (os.cpu_count() or 1) // jobs))


def _grid_entry(entry: dict, throws: Throws, seed: int, device: str, num_envs: int | None, rounds: int,
                walk_path: str | None, handover: str = "throw") -> dict:
    """One row of the grid: one policy (+filter or not) in one regime, on the sweep's throw set."""
    print(f"{entry.get('label', 'grid entry')}: {entry['regime']} {entry.get('row', entry['perception'])} "
          f"{grid_column(entry['barrier'], entry.get('ball_source', 'truth'))} ...", flush=True)
    policy = PolicyAdapter(entry["policy"], entry["perception"], entry["use_filter"], entry.get("ball_source", "truth"),
                           entry.get("gimbal_aim", "oracle"))
    if entry["regime"] == "deployment":
        res = run_deployment_regime(policy, PolicyAdapter(walk_path, "none"), deployment_worlds(len(throws), rounds),
                                    rounds, device, seed, handover=handover)
    else:
        res = run_reset_regime(policy, throws, device, num_envs, seed)
    lo, hi = wilson_interval(res.successes, res.n)
    row = entry.get("row", entry["perception"])
    print(f"{entry['regime']:10s} {row:15s} {grid_column(entry['barrier'], policy.ball_source):25s} "
          f"{res.summary()}", flush=True)
    return dict(regime=entry["regime"], perception=entry["perception"], row=row, barrier=entry["barrier"],
                policy=entry["policy"], ball_source=policy.ball_source, gimbal_aim=policy.gimbal_aim,
                successes=res.successes, throws=res.n,
                falls=sum(res.falls),
                success_pct=100 * res.successes / res.n, ci_low=100 * lo, ci_high=100 * hi,
                fall_pct=100 * sum(res.falls) / res.n, recovery_falls=res.extra.get("recovery_falls", 0),
                handover=res.extra.get("handover", ""),
                walk_policy=walk_path if entry["regime"] == "deployment" else "")


def _write_csv(rows: list[dict], path: Path) -> None:
    import csv

    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _row_label(row: str) -> str:
    return ROW_LABELS.get(row, row)


def results_markdown(rows: list[dict], throws_n: int, seed: int) -> str:
    """The paper's table layout: ours (95 % interval) | paper | difference, per cell; the rows of
    the estimated state cell and the tracker-aimed gimbal cell (where measured) beside the paper's
    row of their perception, the +filter on the estimate beside the +filter on the truth."""
    by = {(r["regime"], r.get("row", r["perception"]), grid_column(r["barrier"], r.get("ball_source", "truth"))): r
          for r in rows}
    estimated = sorted({f"{_row_label(r.get('row', r['perception']))}/{r['barrier']}" for r in rows
                        if r.get("ball_source") == "estimator" and r.get("row") != "state_estimated"
                        and grid_column(r["barrier"], "estimator") != "joint_cbf_filter_estimate"})  # not evident
    source = (f" The ball of {', '.join(estimated)} is the head camera's estimate (estimator.py), "
              "not the truth." if estimated else "")
    extra = sorted({(r["regime"], r["row"]) for r in rows if r.get("row") in ROW_LABELS},
                   key=lambda k: (k[0] != "reset", k[1]))
    deployed_n = sorted({r["throws"] for r in rows if r["regime"] == "deployment"})
    over = (f"{throws_n} seeded throws" if not deployed_n else
            f"{throws_n} seeded reset throws and {'/'.join(map(str, deployed_n))} deployment throws")
    lines = [f"Success % over {over} (seed {seed}); each cell: ours [95 % Wilson] / paper (Δ)."
             + source, "", "| regime | perception | " + " | ".join(COLUMN_LABELS.get(c, c) for c in BARRIER_COLUMNS)
             + " |", "|---|---|" + "---|" * len(BARRIER_COLUMNS)]
    asked = {r["regime"] for r in rows}
    table = [key for key in PAPER if key[0] in asked]  # only the regimes evaluated
    for regime, row in extra:  # after the paper's row of its perception
        at = table.index((regime, ROWS[row])) + 1
        while at < len(table) and table[at][0] == regime and table[at][1] in ROW_LABELS:
            at += 1
        table.insert(at, (regime, row))
    for regime, row in table:
        paper = PAPER[(regime, ROWS[row])]
        cells = []
        for column in BARRIER_COLUMNS:
            ref = paper[PAPER_COLUMN[column]]
            r = by.get((regime, row, column))
            if r is None:
                cells.append(f"— / {ref}")
            else:
                cells.append(f"{r['success_pct']:.0f} [{r['ci_low']:.0f}, {r['ci_high']:.0f}] / {ref} "
                             f"({round(r['success_pct']) - ref:+d})")  # Δ of the shown figures
        lines.append(f"| {regime} | {_row_label(row)} | " + " | ".join(cells) + " |")
    if extra:
        lines += ["", "state (estimated): a state cell trained on the estimate (env.ball_source=estimator), run on "
                  "it; gimbal (tracker): a gimbal cell whose gimbal the tracker aims from its own camera's estimate "
                  "(env.gimbal_aim=tracker); each is compared with the paper's row of its perception."]
    falls = [r for r in rows if r["falls"]]
    name = lambda r: f"{_row_label(r.get('row', r['perception']))}/{r['barrier']}"  # noqa: E731
    lines += ["", f"Falls: {sum(r['falls'] for r in rows)} over all cells"
              + (" (" + ", ".join(f"{r['regime']} {name(r)}: {r['falls']}" for r in falls) + ")"
                 if falls else "")]
    deployed = [r for r in rows if r["regime"] == "deployment"]
    handovers = sorted({r.get("handover") for r in deployed if r.get("handover")})
    walks = sorted({str(r.get("walk_policy")) for r in deployed if r.get("walk_policy")})
    if handovers:
        lines += ["", f"Deployment hand-over: {', '.join(handovers)} (throw: the walk policy holds the robot at "
                  "its station and the dodge policy takes over at the throw, no blend, as the paper runs it; "
                  "station: the dodge policy stands at the station before the throw)"
                  + (f"; walk policy: {', '.join(walks)}." if walks else ".")]
    if deployed:
        lines += ["", "Recovery falls (deployment, outside the trial windows: the dodge policy's 0.5 s after a "
                  "window, the walk back under the walk policy, and with the station hand-over the blend): "
                  + ", ".join(f"{name(r)}: {r.get('recovery_falls', 0)}" for r in deployed)]
    return "\n".join(lines) + "\n"


def plot_success_vs_observability(rows: list[dict], path: Path) -> None:
    """Success per column across the rows, by observability: state oracle, state (estimated), gimbal,
    gimbal (tracker), fixed camera (deployment where measured, else reset; rows not measured are left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {"state": "state oracle", "state_estimated": "state (estimated)", "gimbal": "gimbal",
              "gimbal_tracker": "gimbal (tracker)", "fixed_camera": "fixed camera"}
    present = {r.get("row", r["perception"]) for r in rows}
    order = [k for k in labels if k in present or k in PERCEPTIONS]
    regime = "deployment" if any(r["regime"] == "deployment" for r in rows) else "reset"
    fig, ax = plt.subplots(figsize=(5.5, 3.5), dpi=120)
    by = {(r.get("row", r["perception"]), grid_column(r["barrier"], r.get("ball_source", "truth"))): r
          for r in rows if r["regime"] == regime}
    for k, column in enumerate(BARRIER_COLUMNS):
        cells = [by.get((p, column)) for p in order]
        if not any(cells):
            continue
        xs = [i + 0.04 * (k - 2) for i in range(len(order))]  # side by side, so equal values stay visible
        # NaN where a cell has no policy: the line breaks there instead of running through it; the
        # bars clamped (the Wilson bound of 100 % can round to a hair below it)
        ys = [r["success_pct"] if r else float("nan") for r in cells]
        err = [[max(0.0, r["success_pct"] - r["ci_low"]) if r else float("nan") for r in cells],
               [max(0.0, r["ci_high"] - r["success_pct"]) if r else float("nan") for r in cells]]
        ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=COLUMN_LABELS.get(column, column))
    ax.set_xticks(range(len(order)), [labels[k] for k in order], fontsize=7)
    ax.set_ylabel(f"{regime} success %")
    ax.set_xlabel("observability →  less")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
