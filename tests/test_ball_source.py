"""``env.ball_source=estimator`` in the batched env and the benchmark: the estimate from the env's own
supersampled, noisy masked depth feeds the state oracle and the +filter; result files say so."""

from __future__ import annotations

import json

import torch
from conftest import cpu_config, run_cli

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


def test_pacman_eval_records_the_ball_source(tmp_path, capsys):
    """``evaluate(..., ball_source=...)``: the result file names the source; a camera policy without
    the filter refuses the estimator in one line (exit 2 through the CLI)."""
    res = evaluate("zero", throws_n=2, seed=3, device="cpu", out=str(tmp_path / "est"), barrier_filter=True,
                   ball_source="estimator", record=str(tmp_path / "est.rrd"), record_throws=1)
    saved = json.loads((tmp_path / "est" / "result.json").read_text())
    assert saved["ball_source"] == "estimator" and saved["barrier_filter"] and saved["summary"] == res.summary()
    assert (tmp_path / "est.rrd").stat().st_size > 0
    proc = run_cli(capsys, "eval", "--policy", "zero", "--perception", "fixed_camera", "--ball-source", "estimator",
                   "--throws", "1", "--device", "cpu")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--ball-source estimator feeds a state-oracle policy's ball terms and the +filter" in proc.stderr


def _twin_configs(n: int, *overrides: str):
    """A training config on the estimate and its twin on the truth (randomisation on, joint_cbf:
    shaping and the executed projection, the distillation teacher's group)."""
    common = ("env.barrier=joint_cbf", "env.randomization.enabled=true", "env.reference_init=0",
              "env.throws.standing_fraction=0", "env.throws.interval=[0.2,0.5]",
              "train.distill.teacher=policies/link_cbf_state", *overrides)
    return cpu_config(n, "env.ball_source=estimator", *common), cpu_config(n, *common)


def test_training_on_the_estimate_feeds_the_actor_the_estimate_and_the_critic_the_truth():
    """``env.ball_source=estimator`` in a training env (randomisation, AMP features, terminal
    observations, the teacher group, a joint_cbf cell that executes its projection) beside the
    same env on the truth, the same actions: the physics, rewards, dones, the critic's privileged
    group, the teacher's group and the AMP features are the truth twin's bit for bit (so the
    barriers' training terms, the rewards and the launcher read the truth); the actor differs only
    in its six ball terms, which are the estimate (or the parked ball at rest without a track),
    and so do the terminal observations."""
    n = 4
    cfg_est, cfg_truth = _twin_configs(n, "env.episode_length_s=0.5")  # time-outs: resets and terminal observations
    est, truth = (DodgeEnv(c, amp_features=True, final_obs=True) for c in (cfg_est, cfg_truth))
    start = est.layout["ball_pos_h"].start
    ball = slice(start, start + 6)
    gen = torch.Generator().manual_seed(0)
    differs = dones = 0
    for _ in range(45):
        actions = 0.3 * torch.randn(n, 29, generator=gen)
        obs_e, rew_e, done_e, ext_e = est.step(actions)
        obs_t, rew_t, done_t, ext_t = truth.step(actions)
        assert torch.equal(est.sim.qpos, truth.sim.qpos) and torch.equal(rew_e, rew_t) and torch.equal(done_e, done_t)
        for group in ("privileged", "teacher"):
            assert torch.equal(obs_e[group], obs_t[group]) and torch.equal(ext_e["final_obs"][group],
                                                                          ext_t["final_obs"][group])
        assert torch.equal(ext_e["amp_next"], ext_t["amp_next"])
        for a, b in ((obs_e["actor"], obs_t["actor"]), (ext_e["final_obs"]["actor"], ext_t["final_obs"]["actor"])):
            assert torch.equal(a[:, :start], b[:, :start]) and torch.equal(a[:, ball.stop:], b[:, ball.stop:])
        st = est._state()
        e = est.ball_source.estimate
        park = est._park_qpos(est.home_xy, torch.full((n,), est.cfg.env.estimator.ball_radius))[:, :3]
        seen_pos = torch.where(e.valid.unsqueeze(-1), e.pos_w, park)
        seen_vel = torch.where(e.valid.unsqueeze(-1), e.vel_w, torch.zeros_like(e.vel_w))
        expect = torch.cat([rotate_yaw_inverse(seen_pos - st["pelvis_pos_w"], st["yaw"]),
                            rotate_yaw_inverse(seen_vel - st["base_lin_vel_w"], st["yaw"])], -1)
        assert torch.allclose(obs_e["actor"][:, ball], expect, atol=1e-5)
        kept = ~done_e  # the worlds not reset: their terminal observation is the returned one
        assert torch.equal(ext_e["final_obs"]["actor"][kept], obs_e["actor"][kept])
        differs += int((obs_e["actor"][:, ball] - obs_t["actor"][:, ball]).abs().max() > 0.05)
        dones += int(done_e.sum())
    assert differs > 20 and dones > 0


def test_the_state_cell_fine_tuned_on_the_estimate_is_its_own_grid_row(tmp_path, monkeypatch):
    """``configs/link_cbf_state_est.yaml`` fine-tunes ``policies/link_cbf_state`` (its resume file)
    on the estimate; its export records the ball source, ``pacman-eval`` runs it on the estimate
    by default, and the grid shows it as the "state (estimated)" row, beside a joint_cbf cell's
    +filter on the truth and on the estimate and a tracker-aimed gimbal cell's row. (The grid's
    evaluations are stood in for by a fake that checks each entry's env config: the estimator's
    and the tracker's evaluations are tested on their own.)"""
    import json

    import pytest

    from pacman_rl.config import load_config
    from pacman_rl.contract import actor_layout, policy_metadata
    from pacman_rl.eval import grid
    from pacman_rl.eval.grid import run_grid
    from pacman_rl.eval.trials import PolicyAdapter, Result, eval_config
    from pacman_rl.rl.train import train

    run = tmp_path / "runs" / "link_cbf_state_est"
    train("link_cbf_state_est.yaml", ["device=cpu", "env.num_envs=4", "train.ppo.num_steps_per_env=4",
                                      "train.max_iterations=1167"],
          run_dir=str(run), resume=str(PROJECT_ROOT / "policies" / "link_cbf_state" / "resume.pt"))
    meta = json.loads((run / "export" / "policy.json").read_text())
    assert meta["ball_source"] == "estimator" and meta["iterations"] == 1167 and meta["perception"] == "state"
    assert PolicyAdapter(str(run / "export")).ball_source == "estimator"  # pacman-eval's default: as trained
    assert PolicyAdapter(str(run / "export"), ball_source="truth").ball_source == "truth"

    class Zero(torch.nn.Module):
        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return torch.zeros(obs.shape[0], 29) + 0.0 * obs[:, :1]

    for name, perception, sets in (("joint_cbf_state", "state", []),
                                   ("link_cbf_gimbal", "gimbal", ["env.gimbal_aim=tracker"])):
        export = tmp_path / "runs" / name / "export"
        export.mkdir(parents=True)
        layout = actor_layout(4, perception)
        torch.jit.script(Zero()).save(str(export / "policy.pt"))
        dim = max(s.stop for s in layout.values())
        (export / "policy.json").write_text(json.dumps(policy_metadata(load_config(f"{name}.yaml", sets), layout,
                                                                       dim, 0)))
    ran = []

    def fake_reset_regime(policy, throws, device, num_envs, seed, on_step=None, overrides=()):
        env = eval_config(policy, len(throws), device, seed).env
        ran.append((env.perception, env.barrier, env.ball_source, env.gimbal_aim))
        k = len(ran)  # a different outcome per entry, so that each lands in its own table cell
        return Result(policy.spec, "reset", [i < k % 3 for i in range(len(throws))], [False] * len(throws))

    monkeypatch.setattr(grid, "run_reset_regime", fake_reset_regime)
    rows = run_grid(tmp_path / "runs", tmp_path / "grid", throws_n=4, seed=0, device="cpu", regimes=("reset",))
    assert sorted(ran) == sorted([("state", "none", "estimator", "oracle"), ("state", "none", "truth", "oracle"),
                                  ("state", "joint_cbf_filter", "truth", "oracle"),
                                  ("state", "joint_cbf_filter", "estimator", "oracle"),
                                  ("gimbal", "none", "truth", "tracker")])
    got = {(r["row"], r["barrier"], r["ball_source"], r["gimbal_aim"]) for r in rows}
    assert got == {("state_estimated", "link_cbf", "estimator", "oracle"), ("state", "joint_cbf", "truth", "oracle"),
                   ("state", "joint_cbf_filter", "truth", "oracle"),
                   ("state", "joint_cbf_filter", "estimator", "oracle"),
                   ("gimbal_tracker", "link_cbf", "truth", "tracker")}
    md = (tmp_path / "grid" / "results.md").read_text()
    header = [line for line in md.splitlines() if line.startswith("| regime")][0]
    assert header.endswith("| +filter | +filter (estimate) |")
    estimated = [line for line in md.splitlines() if line.startswith("| reset | state (estimated) |")]
    tracked = [line for line in md.splitlines() if line.startswith("| reset | gimbal (tracker) |")]
    assert len(estimated) == 1 and "/ 88 (" in estimated[0]  # compared with the paper's state Link-CBF cell
    assert len(tracked) == 1 and "/ 95 (" in tracked[0]  # and with its oracle-aimed gimbal cell
    state = [line for line in md.splitlines() if line.startswith("| reset | state |")][0]
    assert state.count("/ 99 (") == 2  # the +filter on the truth and on the estimate, beside each other
    lines = md.splitlines()
    assert lines.index(estimated[0]) == lines.index(state) + 1
    with pytest.raises(SystemExit):  # the grid runs each gimbal cell with its trained aim: no --gimbal-aim
        from pacman_rl import cli

        cli.eval_main(["--grid", str(tmp_path / "runs"), "--gimbal-aim", "oracle", "--device", "cpu"])
