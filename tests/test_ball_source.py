"""``env.ball_source=estimator`` in the batched env and the benchmark: the estimate from the env's own
supersampled, noisy masked depth feeds the state oracle and the +filter; result files say so."""

from __future__ import annotations

import json
import subprocess
import sys

import torch
from conftest import cpu_config

from pacman_rl import PROJECT_ROOT
from pacman_rl.envs import barriers as B
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.eval.benchmark import evaluate
from pacman_rl.rotations import rotate_yaw_inverse


def _env(n: int, *overrides: str) -> DodgeEnv:
    cfg = cpu_config(n, "env.ball_source=estimator", "env.barrier=joint_cbf_filter", "env.reset_yaw=false",
                     "env.reset_joint_noise=0", "env.reference_init=0", "env.home.fraction=0",
                     "env.throws.standing_fraction=0", *overrides)
    env = DodgeEnv(cfg)
    throws = seeded_throws(n, 1)
    env.set_throw_schedule(throws.index(torch.arange(n).unsqueeze(1)), torch.full((n, 1), 5 * env.dt))
    env.reset_all()
    return env


def test_the_oracle_and_the_filter_read_the_estimate():
    """Each step: the state oracle's six actor inputs are the estimate relative to the pelvis in the
    heading frame where its track is valid, else the parked ball at rest; the +filter's target is
    the Joint-CBF projection computed with the estimate (its ball, its validity as the gate, the
    nominal radius), not with the truth. Without input noise the estimate follows the ball to
    ≤ 4 cm RMS over valid in-flight frames (the camera pose read from the simulator the right way
    round)."""
    env = _env(4, "env.estimator.input_noise=false")
    start = env.layout["ball_pos_h"].start
    errors, differs, checked = [], 0, 0
    for _ in range(40):
        st = env._state()
        q_target = env.default_joint_pos.expand(4, -1)
        cbf = env._joint_cbf(q_target)
        est = env.ball_source.estimate
        bc = env.cfg.env.barriers
        pos, vel = B.link_points(env.link_table, env._frames)
        seen_pos = torch.where(est.valid.unsqueeze(-1), est.pos_w, env.seen_ball(st)[0])
        seen_vel = torch.where(est.valid.unsqueeze(-1), est.vel_w, torch.zeros_like(est.vel_w))
        gate = B.threat_gate(est.valid, seen_vel, bc.min_ball_speed, seen_pos - st["pelvis_pos_w"], bc.sensing_range)
        expect = B.joint_cbf(env.link_table, env._frames, pos, vel, seen_pos, seen_vel,
                             torch.full((4,), env.cfg.env.estimator.ball_radius), gate, st["joint_pos"], q_target,
                             env.dt, alpha=bc.joint_alpha, d_buf=bc.buffer, delta_max=bc.urgency_max,
                             t_alert=bc.urgency_time, d_safe=bc.safe_distance)
        assert torch.allclose(cbf.target, expect.target, atol=1e-6)
        truth_gate = B.threat_gate(env.launcher.in_flight, st["ball_vel_w"], bc.min_ball_speed,
                                   st["ball_pos_w"] - st["pelvis_pos_w"], bc.sensing_range)
        differs += int((truth_gate != gate).any())
        obs, _, _, _ = env.step(torch.zeros(4, 29))
        st = env._state()
        est = env.ball_source.estimate
        park = env._park_qpos(env.home_xy, torch.full((4,), env.cfg.env.estimator.ball_radius))[:, :3]
        seen_pos = torch.where(est.valid.unsqueeze(-1), est.pos_w, park)
        seen_vel = torch.where(est.valid.unsqueeze(-1), est.vel_w, torch.zeros_like(est.vel_w))
        expect_pos_h = rotate_yaw_inverse(seen_pos - st["pelvis_pos_w"], st["yaw"])
        expect_vel_h = rotate_yaw_inverse(seen_vel - st["base_lin_vel_w"], st["yaw"])
        actor = obs["actor"]
        assert torch.allclose(actor[:, start : start + 3], expect_pos_h, atol=1e-5)
        assert torch.allclose(actor[:, start + 3 : start + 6], expect_vel_h, atol=1e-5)
        checked += int(est.valid.sum())
        live = est.valid & env.launcher.in_flight & ~env.last_hit
        errors.append((est.pos_w - st["ball_pos_w"]).norm(dim=-1)[live])
    err = torch.cat(errors)
    print(f"{err.numel()} valid in-flight frames, rms {err.pow(2).mean().sqrt():.3f} m")
    assert checked > 40 and err.numel() > 40 and err.pow(2).mean().sqrt() < 0.04
    assert differs > 0  # the estimate's gate is not the truth's at every step (track start)


def test_input_noise_is_the_training_noise_on_its_own_stream():
    """The estimator's input carries the training's depth noise (ragged, offset ball pixels) where
    ``input_noise`` and is the clean render where not; its random stream is not the env's, so the
    physics and throws of a truth run and an estimator run of one seed are the same (without the
    filter, which would act on different estimates)."""
    noisy, clean = _env(2, "env.barrier=none"), _env(2, "env.barrier=none", "env.estimator.input_noise=false")
    truth = DodgeEnv(cpu_config(2, "env.reset_yaw=false", "env.reset_joint_noise=0", "env.reference_init=0",
                                "env.home.fraction=0", "env.throws.standing_fraction=0"))
    throws = seeded_throws(2, 1)
    truth.set_throw_schedule(throws.index(torch.arange(2).unsqueeze(1)), torch.full((2, 1), 5 * truth.dt))
    truth.reset_all()
    diff = 0.0
    for _ in range(20):
        for e in (noisy, clean, truth):
            e.step(torch.zeros(2, 29))
        ball = clean.ball_source.depth < clean.cfg.env.estimator.far
        if ball.any():
            diff = max(diff, float((noisy.ball_source.depth - clean.ball_source.depth).abs()[ball].max()))
        assert torch.equal(noisy.sim.qpos, truth.sim.qpos) and torch.equal(clean.sim.qpos, truth.sim.qpos)
    assert diff > 0.05


def test_pacman_eval_records_the_ball_source(tmp_path):
    """``evaluate(..., ball_source=...)``: the result file names the source; a camera policy without
    the filter refuses the estimator in one line (exit 2 through the CLI)."""
    res = evaluate("zero", throws_n=2, seed=3, device="cpu", out=str(tmp_path / "est"), barrier_filter=True,
                   ball_source="estimator", record=str(tmp_path / "est.rrd"), record_throws=1)
    saved = json.loads((tmp_path / "est" / "result.json").read_text())
    assert saved["ball_source"] == "estimator" and saved["barrier_filter"] and saved["summary"] == res.summary()
    assert (tmp_path / "est.rrd").stat().st_size > 0
    proc = subprocess.run([sys.executable, "-m", "pacman_rl", "eval", "--policy", "zero",
                           "--perception", "fixed_camera",
                           "--ball-source", "estimator", "--throws", "1", "--device", "cpu"],
                          capture_output=True, text=True, cwd=PROJECT_ROOT, timeout=600)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--ball-source estimator feeds a state-oracle policy's ball terms and the +filter" in proc.stderr
