"""What every regime of ``pacman-eval`` shares: the policy adapters, the benchmark's env config,
the per-throw result with its splits and Wilson intervals, the trial log of host-driven throws,
and the progress line.

The adapters: ``statue`` (the frozen default pose), ``zero`` (zero action), or any TorchScript
``policy.pt`` with its ``policy.json``. The regimes (``reset.py``, ``deployment.py``,
``walking.py``) own their protocols; the environment does the physics. Nothing here runs a sweep.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from pacman_rl.config import Config, load_config
from pacman_rl.contract import check_policy, load_policy, trained_with
from pacman_rl.envs.dodge import TRIAL_STEPS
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


START_KINDS = ("reset", "handover", "respawn", "single")
"""How a throw's trial began: ``reset`` (the reset regime: from a clean stand, the dodge policy
standing), ``handover`` (the walk policy kept the robot until this throw: it walked it back from the
last trial, or walked on command, and the dodge policy took over), ``respawn`` (the robot had just
been put at its station in the default stand: a world's first throw, or the one after a fall), and
``single`` (one walking-dodge policy acts throughout, no hand-over)."""


@dataclass
class Result:
    """Outcomes of one policy on one throw set: per throw hit / fall / success, and where the
    regime records them, each throw's threat (``up``) and how its trial began (``starts``)."""

    policy: str
    regime: str
    hits: list[bool]
    falls: list[bool]
    extra: dict = field(default_factory=dict)
    up: list[bool] | None = None
    """Per throw: an UP threat (rising to torso/head height), else DOWN."""
    starts: list[str] | None = None
    """Per throw: how its trial began (``START_KINDS``)."""

    @property
    def n(self) -> int:
        return len(self.hits)

    @property
    def successes(self) -> int:
        return sum(self.outcomes())

    def outcomes(self) -> list[bool]:
        """Per throw: dodged (neither hit nor fall in its trial)."""
        return [not (h or f) for h, f in zip(self.hits, self.falls)]

    def split(self) -> dict[str, tuple[int, int]]:
        """(successes, throws) of each recorded part: ``UP`` and ``DOWN``, each start kind that
        occurs (e.g. ``handover`` and ``respawn``), and the hand-over throws' ``handover UP`` and
        ``handover DOWN``."""
        parts: dict[str, tuple[int, int]] = {}
        ok = self.outcomes()

        def count(name: str, keep: list[bool]) -> None:
            parts[name] = (sum(o for o, k in zip(ok, keep) if k), sum(keep))

        if self.up is not None:
            count("UP", self.up)
            count("DOWN", [not u for u in self.up])
        if self.starts is not None:
            for kind in START_KINDS:
                if kind in self.starts:
                    count(kind, [s == kind for s in self.starts])
                    if self.up is not None and kind == "handover":
                        count(f"{kind} UP", [s == kind and u for s, u in zip(self.starts, self.up)])
                        count(f"{kind} DOWN", [s == kind and not u for s, u in zip(self.starts, self.up)])
        return parts

    def summary(self) -> str:
        """One line: the total with its 95 % interval and falls, then (where recorded) the
        hand-over throws alone with their interval, the respawn throws, UP / DOWN, and the falls
        outside the trials."""
        line = f"success {rate_line(self.successes, self.n)} falls {sum(self.falls)}" if self.n else "no throws"
        parts = self.split()
        if "handover" in parts:
            (su, nu), (sd, nd) = parts["handover UP"], parts["handover DOWN"]
            line += f" | hand-over {rate_line(*parts['handover'])} (UP {su}/{nu} DOWN {sd}/{nd})"
        line += "".join(f" | {kind} {parts[kind][0]}/{parts[kind][1]}" for kind in START_KINDS
                        if kind != "handover" and kind in parts and "handover" in parts)
        if "UP" in parts:
            line += f" | UP {parts['UP'][0]}/{parts['UP'][1]} DOWN {parts['DOWN'][0]}/{parts['DOWN'][1]}"
        if "recovery_falls" in self.extra:
            line += f" | recovery falls {self.extra['recovery_falls']}"
        line += self._takeover_line()
        if "tracking_mae" in self.extra:  # the walking regime
            e = self.extra["tracking_mae"]
            line += (f" | falls outside the trials {self.extra['walk_falls']} ({self.extra['worlds']} worlds × "
                     f"{self.extra['seconds']:g} s) | tracking error vx {e['vx']:.3f} m/s vy {e['vy']:.3f} m/s "
                     f"ωz {e['wz']:.3f} rad/s")
        return line

    def _takeover_line(self) -> str:
        """Where the dodge policy did not take over at the launch on every hand-over throw (the
        switch deciding from the estimator's ball): its hand-over delay, median and 90th
        percentile in ms (UP / DOWN medians), and the throws it never took."""
        steps = self.extra.get("takeover_steps")
        if not steps or self.starts is None:
            return ""
        kinds = [i for i, s in enumerate(self.starts) if s == "handover"]
        if all(steps[i] == 0 for i in kinds):
            return ""
        ms = 1000.0 * self.extra.get("dt", 0.02)

        def median(rows: list[int], q: float = 0.5) -> str:
            taken = sorted(steps[i] for i in rows if steps[i] >= 0)
            return f"{ms * taken[min(int(q * len(taken)), len(taken) - 1)]:.0f}" if taken else "-"

        up = [i for i in kinds if self.up and self.up[i]]
        down = [i for i in kinds if self.up and not self.up[i]]
        never = sum(steps[i] < 0 for i in kinds)
        return (f" | taken over after {median(kinds)} ms median, {median(kinds, 0.9)} ms p90 "
                f"(UP {median(up)}, DOWN {median(down)}), never {never}")

    def record(self) -> dict:
        """The per-throw lists and their split, for ``result.json``."""
        out = {"hits": self.hits, "falls": self.falls}
        if self.up is not None:
            out["up"] = self.up
        if self.starts is not None:
            out["starts"] = self.starts
        out["split"] = {k: {"successes": s, "throws": n} for k, (s, n) in self.split().items()}
        out.update(self.extra)
        out["summary"] = self.summary()
        return out


def rate_line(successes: int, n: int) -> str:
    """``s/n = p% [lo, hi]`` with the 95 % Wilson interval."""
    lo, hi = wilson_interval(successes, n)
    return f"{successes}/{n} = {100.0 * successes / max(n, 1):.1f}% [{100 * lo:.1f}, {100 * hi:.1f}]"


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


class TrialLog:
    """The trials of host-driven throws (the deployment and walking regimes): per (world, throw)
    the first hit or fall inside its trial window, its threat and how it began.

    ``begin`` at a launch (with the start kind of each launching world), ``step`` after every
    control step with that step's hits and falls, then ``TRIAL_STEPS`` steps after its launch (or
    at its first fall) the trial closes and the world's next throw may come (``open`` tells)."""

    def __init__(self, n: int, rounds: int, device):
        self.rounds = rounds
        self.hit = torch.zeros(n, rounds, dtype=torch.bool, device=device)
        self.fall = torch.zeros_like(self.hit)
        self.up = torch.zeros_like(self.hit)
        self.start = torch.zeros(n, rounds, dtype=torch.long, device=device)
        self.done = torch.zeros(n, dtype=torch.long, device=device)
        """(N,) throws whose trial has closed."""
        self.open = torch.zeros(n, dtype=torch.bool, device=device)
        """(N,) a trial is running."""
        self.steps = torch.zeros(n, dtype=torch.long, device=device)
        """(N,) control steps since the running trial's launch."""
        self.taken = torch.full((n, rounds), -1, dtype=torch.long, device=device)
        """(N, rounds) the step of each trial (0: the launch's first) at which the dodge policy
        first acted (``acting``); -1 where it never did (or no regime told)."""
        self._rows = torch.arange(n, device=device)

    def _k(self) -> torch.Tensor:
        return self.done.clamp(max=self.rounds - 1)

    def begin(self, mask: torch.Tensor, up: torch.Tensor, start: str | torch.Tensor) -> None:
        """Trials start in the worlds of ``mask`` (N,): their threats ``up`` (N,) and start kinds
        (a ``START_KINDS`` name, or (N,) indices into it)."""
        k = self._k()
        code = torch.full_like(self.done, START_KINDS.index(start)) if isinstance(start, str) else start
        self.up[self._rows, k] = torch.where(mask, up.bool(), self.up[self._rows, k])
        self.start[self._rows, k] = torch.where(mask, code, self.start[self._rows, k])
        self.open |= mask
        self.steps.masked_fill_(mask, 0)

    def acting(self, dodge: torch.Tensor) -> None:
        """Before a control step: ``dodge`` (N,) where the dodge policy has a part in its action.
        Latches the step of each running trial at which it first does (``taken``)."""
        k = self._k()
        first = self.open & dodge & (self.taken[self._rows, k] < 0)
        self.taken[self._rows, k] = torch.where(first, self.steps, self.taken[self._rows, k])

    def step(self, hit: torch.Tensor, fall: torch.Tensor) -> torch.Tensor:
        """Latch this control step's ``hit`` and ``fall`` (N,) into the running trials; returns (N,)
        the worlds whose trial closed at this step (its window over, or a fall)."""
        k, open_ = self._k(), self.open
        self.steps += open_.long()
        self.hit[self._rows, k] |= open_ & hit
        self.fall[self._rows, k] |= open_ & fall
        closed = open_ & ((self.steps >= TRIAL_STEPS) | self.fall[self._rows, k])
        self.done += closed.long()
        self.open &= ~closed
        return closed

    @property
    def finished(self) -> torch.Tensor:
        """(N,) every throw of the world has had its trial."""
        return self.done >= self.rounds

    def result(self, policy: str, regime: str, extra: dict | None = None, takeover: bool = False) -> Result:
        """World-major per-throw outcomes (a fall that came with a hit counts as the hit);
        ``takeover``: the regime told ``acting``, and ``extra`` gets ``takeover_steps`` per throw."""
        extra = dict(extra or {})
        if takeover:
            extra["takeover_steps"] = self.taken.flatten().cpu().tolist()
        return Result(policy, regime, self.hit.flatten().cpu().tolist(),
                      (self.fall & ~self.hit).flatten().cpu().tolist(), extra,
                      up=self.up.flatten().cpu().tolist(),
                      starts=[START_KINDS[i] for i in self.start.flatten().cpu().tolist()])
