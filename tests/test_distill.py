"""DAgger distillation (``train.distill.teacher``): the teacher's observation, the mixing schedule, the
student learning the teacher's actions, the export, and one-line errors for a wrong teacher."""

from __future__ import annotations

import json
import shutil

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
                                                 "train.distill.mix_iterations=2", "train.distill.epochs=4"])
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
