"""``pacman-eval``: the controlled dodge benchmark (SPEC §10) with seeded throws.

Owns the throw set of a sweep (drawn from a seed, saved with the results, identical for every
policy: ``throws_record``) and one policy's evaluation in a regime with its result files
(``evaluate``). The regimes are ``reset.py``, ``deployment.py`` and ``walking.py``, what they share
``trials.py``, the sweep over every cell ``grid.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.eval.deployment import deployment_throws, deployment_worlds, run_deployment_regime
from pacman_rl.eval.reset import run_reset_regime
from pacman_rl.eval.trials import PolicyAdapter, Result
from pacman_rl.eval.walking import run_walking_regime, walking_record, walking_worlds

REGIMES = ("reset", "deployment", "walking")
CAMERA_NOISE = ("off", "train")
"""What the depth camera's randomisation is in an evaluation: ``off`` (clean frames, the paper's
benchmark) or ``train`` (the training's: dropout, depth noise, edge flicker, the wobbling
clutter; seeded by the sweep's seed)."""


def camera_overrides(camera_noise: str) -> tuple[str, ...]:
    """The env-config overrides of ``--camera-noise``."""
    if camera_noise not in CAMERA_NOISE:
        raise ValueError(f"--camera-noise {camera_noise!r}: expected one of {', '.join(CAMERA_NOISE)}")
    return ("env.camera.randomize=true",) if camera_noise == "train" else ()
DEFAULT_ROUNDS = {"deployment": 12, "walking": 4}
"""Throws per world where a regime fires several (``--rounds``)."""
WALK_ONLY_WORLDS = 64
"""The walking regime of a walk policy alone (no throws): worlds, unless ``--num-envs`` says."""


def dodge_adapter(spec: str, perception=None, barrier_filter=False, ball_source=None, gimbal_aim=None):
    """The dodge policy of an evaluation (``--policy``): a walk export given there is one line
    naming ``--walk-policy``."""
    adapter = PolicyAdapter(spec, perception, barrier_filter, ball_source, gimbal_aim)
    if adapter.meta.get("perception") == "none":
        raise ValueError(f"--policy {spec} is a walk policy (perception none, no ball in its inputs): pass it as "
                         "--walk-policy, with a dodge policy as --policy (or alone in --regime walking --throws 0)")
    return adapter


def walk_adapter(spec: str) -> PolicyAdapter:
    """The walk policy of an evaluation (``--walk-policy``): a dodge export given there is one line
    naming the flag and the cause."""
    adapter = PolicyAdapter(spec, "none")
    seen = adapter.meta.get("perception")
    if seen not in (None, "none"):
        raise ValueError(f"--walk-policy {spec} is a {seen} dodge policy, not a walk policy (an export of "
                         "configs/walk.yaml, perception none): pass it as --policy")
    return adapter


def throws_record(regime: str, throws_n: int, seed: int, rounds: int = 12, worlds: int | None = None,
                  walking_rounds: int | None = None, seconds: float = 20.0) -> dict:
    """``throws.json``: the throws a regime's sweep of ``throws_n`` throws runs (the deployment
    regime's as (worlds, rounds) lists, world-major, UP and DOWN alternating; the walking regime's
    plan of ``worlds`` worlds over ``seconds``: commands, their start steps, throw steps, throws)."""
    if regime == "walking":
        return walking_record(worlds, walking_rounds, seconds, seed)
    if regime == "deployment":
        worlds = deployment_worlds(throws_n, rounds)
        return {"seed": seed, "regime": regime, "worlds": worlds, "rounds": rounds,
                **deployment_throws(worlds, rounds, seed).as_dict()}
    return {"seed": seed, "regime": regime, **seeded_throws(throws_n, seed).as_dict()}


def evaluate(policy_spec: str | None, throws_n: int = 100, seed: int = 0, regime: str = "reset",
             device: str = "auto", num_envs: int | None = None, out: str | None = None,
             perception: str | None = None, barrier_filter: bool = False, walk_policy: str | None = None,
             rounds: int | None = None, record: str | None = None, record_throws: int = 4,
             ball_source: str | None = None, handover: str = "throw", gimbal_aim: str | None = None,
             seconds: float = 20.0, camera_noise: str = "off", overrides=()) -> Result:
    """One policy on ``throws_n`` seeded throws in ``regime`` (``reset``, ``deployment``: with
    ``walk_policy`` between throws; ``walking``: throws at a robot walking on seeded commands, with
    or without ``walk_policy``, or ``walk_policy`` alone and no throws); ``ball_source`` and
    ``gimbal_aim`` default to what the policy was trained with (``policy.json``), else truth and
    the oracle. ``camera_noise`` (``CAMERA_NOISE``): ``train`` turns the depth camera's training
    randomisation on (seeded by ``seed``: reproducible); ``overrides`` (``key=value``) go on the
    benchmark's env config after it."""
    if num_envs is not None and num_envs < 1:
        raise ValueError(f"--num-envs must be ≥ 1, got {num_envs}")
    if regime not in REGIMES:
        raise ValueError(f"regime {regime!r}: expected one of {', '.join(REGIMES)}")
    policy = dodge_adapter(policy_spec, perception, barrier_filter, ball_source, gimbal_aim) if policy_spec else None
    walk = walk_adapter(walk_policy) if walk_policy else None
    rounds = rounds or DEFAULT_ROUNDS.get(regime, 1)
    overrides = (*camera_overrides(camera_noise), *overrides)
    if regime == "walking":
        worlds = num_envs or (walking_worlds(throws_n, rounds) if throws_n else WALK_ONLY_WORLDS)
        result = run_walking_regime(policy, walk, worlds, rounds if throws_n else 0, seconds, device, seed,
                                    overrides=overrides)
    elif policy is None:
        raise ValueError(f"the {regime} regime needs a dodge policy (--policy)")
    elif regime == "deployment":
        if walk is None:
            raise ValueError("--regime deployment needs --walk-policy (an export of configs/walk.yaml)")
        result = run_deployment_regime(policy, walk, deployment_worlds(throws_n, rounds), rounds, device, seed,
                                       handover=handover, overrides=overrides)
    else:
        from pacman_rl.viz.record import ClearanceTrace, RerunRecorder, chain

        throws = seeded_throws(throws_n, seed)
        trace = ClearanceTrace() if out else None
        recorder = None
        if record:
            from pacman_rl.sim.scene import build_model

            recorder = RerunRecorder(record, list(range(min(record_throws, throws_n))),
                                     build_model(gimbal=policy.perception == "gimbal"))
        result = run_reset_regime(policy, throws, device, num_envs, seed, on_step=chain(trace, recorder),
                                  overrides=overrides)
        if trace is not None:
            Path(out).mkdir(parents=True, exist_ok=True)
            trace.plot(Path(out) / "barrier_trace.png", result.hits[: len(trace.rows[0])], 0.02,
                       f"{policy_spec}: min clearance per throw (red: hit)")
    if out:
        out_dir = Path(out)
        out_dir.mkdir(parents=True, exist_ok=True)
        record_args = (result.extra["worlds"], rounds if throws_n else 0, seconds) if regime == "walking" else ()
        (out_dir / "throws.json").write_text(json.dumps(throws_record(regime, throws_n, seed, rounds, *record_args)))
        payload = {"policy": policy_spec, "regime": regime, "seed": seed, "throws": result.n,
                   "camera_noise": camera_noise, **({"overrides": list(overrides)} if overrides else {}),
                   **({"perception": policy.perception, "barrier_filter": barrier_filter,
                       "ball_source": policy.ball_source,
                       "gimbal_aim": policy.gimbal_aim if policy.perception == "gimbal" else None} if policy else {}),
                   **({"walk_policy": walk_policy} if regime in ("deployment", "walking") else {}),
                   **result.record()}
        tmp = out_dir / "result.json.tmp"
        tmp.write_text(json.dumps(payload, indent=1))
        tmp.replace(out_dir / "result.json")
    return result
