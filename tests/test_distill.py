"""DAgger distillation (``train.distill.teacher``): the teacher's observation, the mixing schedule, the
student learning the teacher's actions, the export, and one-line errors for a wrong teacher."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import cpu_config

from pacman_rl.config import ConfigError, load_config
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.rl.train import train

TINY = ["device=cpu", "env.num_envs=8", "train.distill.num_steps_per_env=8", "train.save_interval=1",
        "train.actor_hidden_dims=[64,32]", "train.critic_hidden_dims=[64,32]", "train.amp=false"]


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """A (barely) trained link_cbf state cell, exported as a teacher. Its network starts from
    torch's global generator, whose seed differs from process to process: seeded here, so the
    teacher (and the losses below) do not depend on the run."""
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("teacher")
    train("link_cbf_state.yaml", [*TINY, "train.max_iterations=1"], run_dir=str(out))
    yield out
    shutil.rmtree(out, ignore_errors=True)  # module-scoped: pytest's retention policy keeps it otherwise


@pytest.mark.parametrize("perception", ["fixed_camera", "gimbal"])
def test_teacher_group_is_the_state_oracle_observation(teacher, perception):
    student = DodgeEnv(cpu_config(3, f"env.perception={perception}", f"train.distill.teacher={teacher}",
                                  "env.throws.interval=[0.2,0.3]", "env.camera.randomize=false"))
    oracle = DodgeEnv(cpu_config(3, "env.perception=state", "env.throws.interval=[0.2,0.3]"))
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):  # same seed, same actions: the same worlds (the camera does not act on them)
        actions = 0.3 * torch.randn(3, 29, generator=gen)
        obs_s, *_ = student.step(actions)
        obs_o, *_ = oracle.step(actions)
    if perception == "fixed_camera":  # the gimbal's own servo moves the head's mass: compare within one env
        torch.testing.assert_close(obs_s["teacher"], obs_o["actor"])
    teach, act = obs_s["teacher"], obs_s["actor"]
    assert teach.shape == (3, 390)
    layout = student.layout
    for name in ("base_ang_vel", "projected_gravity", "command", "joint_pos", "joint_vel", "last_action"):
        s = layout[name]
        start = oracle.layout[name].start
        assert torch.equal(teach[:, start : start + s.stop - s.start], act[:, s.start : s.stop]), name


def test_dagger_mixes_the_teacher_out_and_the_student_learns_it(teacher, tmp_path):
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("link_cbf_fixedcam.yaml", [*TINY, f"train.distill.teacher={teacher}",
                                                 "train.distill.mix_iterations=2", "train.distill.reuse=8",
                                                 "train.distill.batch_size=32"])
    env = DodgeEnv(cfg)
    torch.manual_seed(0)  # the student's initial weights and the mixing draws
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    alg = runner.alg
    obs = env.get_observations()
    with torch.inference_mode():
        executed = alg.act(obs)
    torch.testing.assert_close(executed, alg.teacher(obs))  # β = 1 before the first update
    alg.transition.clear()
    losses = []
    for _ in range(4):
        with torch.inference_mode():
            for _ in range(cfg.train.distill.num_steps_per_env):
                actions = alg.act(obs)
                obs, rew, done, extras = env.step(actions)
                alg.process_env_step(obs, rew, done, extras)
        losses.append(alg.update())
    assert [round(stats["Distillation/teacher_mix"], 3) for _, stats in losses] == [1.0, 0.5, 0.0, 0.0]
    with torch.inference_mode():
        executed = alg.act(obs)
    torch.testing.assert_close(executed, alg.student.output_mean)  # β = 0: the student acts alone
    behaviour = [loss["behavior"] for loss, _ in losses]
    print("behaviour loss per update:", [round(x, 4) for x in behaviour])
    # each update's loss is over its own rollout (and the student's normaliser moves after each), so
    # single updates are noisy: the last two against the first two (seeds 0, 1, 2: 0.43, 0.17, 0.37)
    assert sum(behaviour[2:]) < 0.5 * sum(behaviour[:2])


def test_the_dataset_aggregates_rollouts_relabelled_by_the_teacher(teacher):
    """With the student acting alone (β = 0), every state of three rollouts is in the dataset with
    the teacher's action for it, not the executed one, and minibatches come from every rollout."""
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("link_cbf_fixedcam.yaml", [*TINY, f"train.distill.teacher={teacher}",
                                                 "train.distill.mix_iterations=0", "train.distill.batch_size=64"])
    env = DodgeEnv(cfg)
    alg = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg).alg
    obs = env.get_observations()
    labels, executed, seen = [], [], []
    for _ in range(3):
        with torch.inference_mode():
            for _ in range(cfg.train.distill.num_steps_per_env):
                actions = alg.act(obs)
                labels.append(alg.teacher(obs))
                executed.append(actions)
                seen.append(obs["actor"])
                obs, rew, done, extras = env.step(actions)
                alg.process_env_step(obs, rew, done, extras)
        _, stats = alg.update()
    n = 3 * cfg.train.distill.num_steps_per_env * env.num_envs
    data = alg.dataset
    assert data.count == n and stats["Distillation/dataset_states"] == n
    torch.testing.assert_close(data.actions[:n], torch.cat(labels))  # the teacher's labels, in order
    assert (data.actions[:n] - torch.cat(executed)).abs().max() > 1e-3  # not what was executed
    torch.testing.assert_close(data.obs[:n].float(), torch.cat(seen), atol=2e-3, rtol=1e-3)  # fp16
    # gradient steps per update: reuse x the new states, in batches
    assert stats["Distillation/gradient_steps"] == -(-4 * n // 3 // 64)
    # a large draw covers every rollout's states
    per_rollout = n // 3
    torch.manual_seed(0)
    drawn, _ = data.sample(1024)
    rollout_of = {tuple(data.obs[i].tolist()): i // per_rollout for i in range(n)}
    assert {rollout_of[tuple(x.half().tolist())] for x in drawn} == {0, 1, 2}


def test_dataset_ring_keeps_the_newest_states():
    from pacman_rl.rl.distill import AggregatedDataset, cosine_learning_rate

    data = AggregatedDataset(5, 2, 1, "cpu")
    for k in range(4):  # 4 rollouts of 2 states: the oldest 3 states are overwritten
        data.add(torch.full((2, 2), float(k)), torch.full((2, 1), float(k)))
    assert data.count == 5 and sorted(data.actions.flatten().tolist()) == [1.0, 2.0, 2.0, 3.0, 3.0]
    assert data.newest(2).tolist() == [[3.0, 3.0], [3.0, 3.0]]
    data.add(torch.arange(14.0).view(7, 2), torch.arange(7.0).view(7, 1))  # more than it holds
    assert sorted(data.actions.flatten().tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    assert cosine_learning_rate(0, 1e-3, 1e-4, 100) == pytest.approx(1e-3)
    assert cosine_learning_rate(50, 1e-3, 1e-4, 100) == pytest.approx(5.5e-4)
    assert cosine_learning_rate(500, 1e-3, 1e-4, 100) == pytest.approx(1e-4)
    assert cosine_learning_rate(7, 1e-3, 1e-4, 0) == 1e-3


def test_distilled_student_trains_exports_and_resumes(teacher, tmp_path):
    run = tmp_path / "student"
    train("link_cbf_fixedcam.yaml", [*TINY, f"train.distill.teacher={teacher}", "train.max_iterations=2"],
          run_dir=str(run))
    meta = json.loads((run / "export" / "policy.json").read_text())
    assert meta["perception"] == "fixed_camera" and meta["obs_dim"] == 960
    assert "success_rate" in (run / "curve.csv").read_text().splitlines()[0]  # the same learning curves as RL
    train("link_cbf_fixedcam.yaml", [*TINY, f"train.distill.teacher={teacher}", "train.max_iterations=3"],
          run_dir=str(run), resume=str(run / "resume.pt"))
    ckpt = torch.load(run / "latest.pt", weights_only=False)
    assert ckpt["iter"] == 2 and ckpt["dagger_updates"] == 3


def test_a_teacher_must_be_a_state_policy_of_the_same_barrier(teacher, tmp_path):
    with pytest.raises(ConfigError, match="barrier 'link_cbf'"):
        train("none_fixedcam.yaml", [*TINY, f"train.distill.teacher={teacher}"], run_dir=str(tmp_path / "a"))
    camera = tmp_path / "camera_teacher"
    train("link_cbf_fixedcam.yaml", [*TINY, "train.max_iterations=1"], run_dir=str(camera))
    with pytest.raises(ConfigError, match="state-oracle"):
        train("link_cbf_gimbal.yaml", [*TINY, f"train.distill.teacher={camera}"], run_dir=str(tmp_path / "b"))
    with pytest.raises(FileNotFoundError, match="no exported policy"):
        train("link_cbf_gimbal.yaml", [*TINY, f"train.distill.teacher={tmp_path / 'nothing'}"],
              run_dir=str(tmp_path / "c"))


def test_a_conv_student_trains_exports_and_runs_in_the_deploy_loop(teacher, tmp_path):
    """``train.actor_network=conv``: the depth frames through the conv encoder; the export takes the
    same flat observation (policy.json unchanged), reproduces the student and drives the deploy loop."""
    from pacman_rl.contract import load_policy
    from pacman_rl.deploy.loop import DeployLoop
    from pacman_rl.deploy.mujoco_backend import MujocoBackend
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    run = tmp_path / "conv"
    conv = [*TINY, f"train.distill.teacher={teacher}", "train.actor_network=conv", "train.conv_channels=[4,8]",
            "train.conv_latent=16"]
    train("link_cbf_fixedcam.yaml", [*conv, "train.max_iterations=1"], run_dir=str(run))
    module, meta = load_policy(run / "export")
    assert meta["obs_dim"] == 960 and any(isinstance(m, torch.nn.Conv2d) or "Conv2d" in m.original_name
                                          for m in module.modules())
    cfg = load_config("link_cbf_fixedcam.yaml", conv)
    env = DodgeEnv(cfg)
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    runner.load(str(run / "resume.pt"))  # the student as its resume file restores it: the export's weights
    obs = env.get_observations()
    with torch.no_grad():
        torch.testing.assert_close(module(obs["actor"]), runner.alg.student(obs), atol=1e-6, rtol=1e-6)
    stats = DeployLoop(run / "export", MujocoBackend(), realtime=False).run(0.4)
    assert len(stats.latencies) == 20 and all(np.isfinite(t).all() for t in stats.targets)
    with pytest.raises(ConfigError, match="train.actor_network = conv is for a camera policy"):
        load_config("link_cbf_state.yaml", ["train.actor_network=conv"])
