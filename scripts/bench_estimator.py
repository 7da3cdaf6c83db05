"""Accuracy of the ball-state estimator on seeded benchmark throws, the training's depth noise on.

    python scripts/bench_estimator.py [--throws 200] [--seed 0] [--set env.camera.depth_offset=0 ...] [--out F.json]

The benchmark's reset-regime protocol (``pacman-eval``: a clean stand, ``SETTLE_STEPS`` of
standing, then one seeded throw of the benchmark distribution per world) with the zero-action
policy and ``env.ball_source=estimator``: the env renders its head camera at
``env.estimator.supersample`` × (16 × 9) = 64 × 36 (one ray per pixel), corrupts it with the
training's depth noise (the knobs of ``env.camera``: ball dropout 0.02, pixel dropout 0.10, a
coherent depth offset of ± 0.15 m per frame, jitter σ 0.03 m, edge flicker 0.15) and runs the
estimator over all worlds at once. Each control step the estimate is compared with the
simulator's ball, up to the ball's first contact with the robot (a hit does not end the episode
here; what follows it is a deflected ball, not the throw). Printed (and written to ``--out``):
per bin of time since launch (0–0.6 s), the
position and velocity RMS error over the throws with a valid track then, and the valid share; the
same over every valid frame from 100 ms after the ball first entered the view (to 0.6 s after
launch); the share of throws whose track was valid within 100 ms of first sight; the machine.
``--set`` overrides config fields (e.g. an ablation of one noise term). ``--filter`` runs the
+filter (Joint-CBF projection) on the estimate and compares it, step by step on the same states,
with the projection the truth would give (how often each acts, how far their targets differ).
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from pacman_rl.cli import ScriptParser, positive_int, run_script  # noqa: E402

BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
"""Time-since-launch bins, s."""
AFTER_SIGHT = 0.1
"""The targets count from this long after the ball first enters the view, s."""


def truth_projection(env, q_target: torch.Tensor):
    """The Joint-CBF projection of ``q_target`` (N, 29) with the simulator's ball (what
    ``DodgeEnv._joint_cbf`` computes with ``env.ball_source=truth``), on the env's current state."""
    from pacman_rl.envs import barriers as B

    st, bc = env._state(), env.cfg.env.barriers
    pos, vel, gate = env._threat(st, env.launcher.in_flight, bc.sensing_range)
    return B.joint_cbf(env.link_table, env._frames, pos, vel, st["ball_pos_w"], st["ball_vel_w"], env.sim.ball_radius,
                       gate, st["joint_pos"], q_target, env.dt, alpha=bc.joint_alpha, d_buf=bc.buffer,
                       delta_max=bc.urgency_max, t_alert=bc.urgency_time, d_safe=bc.safe_distance)


def run(throws_n: int, seed: int, overrides: list[str], flight_s: float = 0.6, use_filter: bool = False) -> dict:
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.envs.launcher import seeded_throws
    from pacman_rl.eval.trials import SETTLE_STEPS, PolicyAdapter, eval_config

    policy = PolicyAdapter("zero", "state", use_filter, "estimator")
    env = DodgeEnv(eval_config(policy, throws_n, "cpu", seed, overrides))
    env.terminate_on_hit = False  # no auto-reset at the hit: the flight's records end there instead
    throws = seeded_throws(throws_n, seed)
    env.set_throw_schedule(throws.index(torch.arange(throws_n).unsqueeze(1)),
                           torch.full((throws_n, 1), SETTLE_STEPS * env.dt))
    env.reset_all()
    dt = env.dt
    steps = SETTLE_STEPS + int(math.ceil((flight_s + 0.15) / dt)) + 2
    rows = []  # per step: (since launch (N,), in flight (N,), visible (N,), valid (N,), pos err (N,), vel err (N,))
    launched_at = torch.full((throws_n,), -1)
    over = torch.zeros(throws_n, dtype=torch.bool)  # the ball touched the robot, or the episode ended
    zero = torch.zeros(throws_n, 29)
    cbf = []  # per step (filter): (in flight (N,), true acts, estimate acts, ‖Δ target‖, ‖true correction‖)
    t0 = time.monotonic()
    for step in range(steps):
        if use_filter:  # both projections of the same target on the same state, before the step
            q_target = env.default_joint_pos + env.action_scale * zero
            seen, true = env._joint_cbf(q_target), truth_projection(env, q_target)
            cbf.append((~over & (launched_at >= 0), true.acting, seen.acting, (seen.target - true.target).norm(dim=-1),
                        (true.target - q_target).norm(dim=-1)))
        _, _, done, _ = env.step(zero)
        launched_at = torch.where((launched_at < 0) & env.launcher.launched, step, launched_at)
        over |= (launched_at >= 0) & (env.last_hit | done)
        st = env._state()
        est = env.ball_source.estimate
        since = torch.where((launched_at >= 0) & ~over, (step - launched_at) * dt, torch.full((throws_n,), -1.0))
        rows.append((since.clone(), env.launcher.in_flight.clone(), env.ball_source.visible.clone(),
                     est.valid.clone(), (est.pos_w - st["ball_pos_w"]).norm(dim=-1),
                     (est.vel_w - st["ball_vel_w"]).norm(dim=-1)))
    wall = time.monotonic() - t0
    since, flying, visible, valid, e_pos, e_vel = (torch.stack(c, 1) for c in zip(*rows))  # (N, T)
    extra = {}
    if use_filter:
        live, t_act, s_act, d_target, t_corr = (torch.stack(c, 1) for c in zip(*cbf))
        either = live & (t_act | s_act)
        extra["filter"] = {
            "steps_in_flight": int(live.sum()),
            "true_acts": int((live & t_act).sum()), "estimate_acts": int((live & s_act).sum()),
            "both_act": int((live & t_act & s_act).sum()),
            "target_diff_rms_rad": float(d_target[either].pow(2).mean().sqrt()) if either.any() else 0.0,
            "true_correction_rms_rad": (float(t_corr[live & t_act].pow(2).mean().sqrt())
                                        if (live & t_act).any() else 0.0),
        }
    return summarise(since, flying, visible, valid, e_pos, e_vel, dt, flight_s) | extra | {
        "throws": throws_n, "seed": seed, "overrides": overrides, "wall_s": round(wall, 1),
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}"}


def summarise(since, flying, visible, valid, e_pos, e_vel, dt: float, flight_s: float) -> dict:
    """The accuracy table from per-world, per-step records (N, T)."""
    n = since.shape[0]
    window = (since >= 0) & (since < flight_s + 1e-9)
    seen = visible & window
    first = torch.where(seen.any(1), seen.float().argmax(1), torch.full((n,), -1))
    steps = torch.arange(since.shape[1]).unsqueeze(0)
    k_after = int(round(AFTER_SIGHT / dt))
    after = (first.unsqueeze(1) >= 0) & (steps >= (first + k_after).unsqueeze(1)) & window
    by = (first.unsqueeze(1) >= 0) & (steps >= first.unsqueeze(1)) & (steps <= (first + k_after).unsqueeze(1))
    valid_by = (valid & by).any(1) & (first >= 0)

    def rms(x, m):
        return float(x[m].pow(2).mean().sqrt()) if m.any() else float("nan")

    bins = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = window & (since >= lo - 1e-9) & (since < hi - 1e-9)
        mv = m & valid
        bins.append({"from_s": lo, "to_s": hi, "pos_rms_m": rms(e_pos, mv), "vel_rms_mps": rms(e_vel, mv),
                     "valid_share": float(mv.sum() / m.sum().clamp(min=1)),
                     "in_view_share": float((m & visible).sum() / m.sum().clamp(min=1))})
    return {
        "bins": bins,
        "after_sight": {"pos_rms_m": rms(e_pos, after & valid), "vel_rms_mps": rms(e_vel, after & valid),
                        "valid_share": float((after & valid).sum() / after.sum().clamp(min=1))},
        "valid_by_100ms_after_sight": float(valid_by.float().mean()),
        "never_in_view": int((first < 0).sum()),
        "first_sight_s": float(since.gather(1, first.clamp(min=0).unsqueeze(1)).squeeze(1)[first >= 0].mean())
        if (first >= 0).any() else float("nan"),
    }


def markdown(result: dict) -> str:
    lines = ["| since launch, s | position RMS, cm | velocity RMS, m/s | valid | ball in view |",
             "|---|---:|---:|---:|---:|"]
    for b in result["bins"]:
        lines.append(f"| {b['from_s']:.1f}–{b['to_s']:.1f} | {100 * b['pos_rms_m']:.1f} | {b['vel_rms_mps']:.2f} | "
                     f"{100 * b['valid_share']:.0f} % | {100 * b['in_view_share']:.0f} % |")
    a = result["after_sight"]
    lines.append(f"| from 100 ms after first sight | **{100 * a['pos_rms_m']:.1f}** | **{a['vel_rms_mps']:.2f}** | "
                 f"{100 * a['valid_share']:.0f} % | |")
    lines += ["", f"valid by 100 ms after first sight: **{100 * result['valid_by_100ms_after_sight']:.1f} %** of "
                  f"{result['throws']} throws ({result['never_in_view']} never in view); first sight "
                  f"{1000 * result['first_sight_s']:.0f} ms after launch on average"]
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = ScriptParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throws", type=positive_int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    ap.add_argument("--filter", action="store_true",
                    help="run the +filter on the estimate and compare its projection with the truth's each step")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    result = run(args.throws, args.seed, args.set, use_filter=args.filter)
    print(markdown(result))
    if args.filter:
        f = result["filter"]
        print(f"\n+filter (zero-action policy) on the estimate vs on the truth, same states, "
              f"{f['steps_in_flight']} world-steps of flight: the truth's projection acts on {f['true_acts']}, the "
              f"estimate's on {f['estimate_acts']}, both on {f['both_act']}; where either acts, their targets "
              f"differ by {f['target_diff_rms_rad']:.3f} rad RMS (the truth's correction: "
              f"{f['true_correction_rms_rad']:.3f} rad RMS)")
    print(f"({result['throws']} seeded throws, seed {result['seed']}, {' '.join(args.set) or 'the training noise'}; "
          f"{result['machine']}; {result['wall_s']} s)")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    run_script(main)
