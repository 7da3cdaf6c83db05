"""Tiny training runs on the CPU: checkpoints, exports, resume, and 2-process gloo training."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pacman_rl.config import ConfigError
from pacman_rl.contract import load_policy
from pacman_rl.rl.train import train

TINY = ["device=cpu", "env.num_envs=8", "train.ppo.num_steps_per_env=4", "train.save_interval=1",
        "train.actor_hidden_dims=[64,32]", "train.critic_hidden_dims=[64,32]", "train.amp.pairs_per_step=2",
        "train.amp.hidden_dims=[64,32]"]


def _amp():
    """AMP needs the committed motion clips; fall back to plain PPO where none exist yet."""
    motions = Path(__file__).resolve().parents[1] / "motions"
    return "train.amp=true" if any(motions.glob("*.npz")) else "train.amp=false"


@pytest.fixture(scope="module")
def state_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("state_run")
    train("link_cbf_state.yaml", [*TINY, _amp(), "train.max_iterations=2"], run_dir=str(out))
    yield out
    shutil.rmtree(out, ignore_errors=True)  # module-scoped: pytest's retention policy keeps it otherwise


def test_run_writes_checkpoints_and_exports(state_run):
    for name in ("model_1.pt", "model_2.pt", "latest.pt", "export/policy.pt", "export/policy.json",
                 "export/model_2/policy.pt"):
        assert (state_run / name).is_file(), name
    assert not list(state_run.glob("*.tmp"))
    meta = json.loads((state_run / "export" / "policy.json").read_text())
    assert meta["perception"] == "state" and meta["obs_dim"] == 390 and meta["joint_names"][0] == "left_hip_pitch_joint"
    assert meta["layout"]["joint_pos"] == {"start": 6 * 4 + 3 * 4, "frames": 4, "dim": 29}
    assert meta["iterations"] == 2 and meta["algorithm"] == "ppo"
    ckpt = torch.load(state_run / "latest.pt", weights_only=False)
    assert ckpt["iter"] == 1 and "optimizer_state_dict" in ckpt


def test_export_reproduces_the_training_policy(state_run):
    from pacman_rl.config import load_config
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("link_cbf_state.yaml", [*TINY, "train.amp=false"])
    env = DodgeEnv(cfg)
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    runner.load(str(state_run / "latest.pt"), load_cfg={"actor": True})
    module, meta = load_policy(state_run / "export")
    obs = env.get_observations()
    with torch.no_grad():
        expect = runner.alg.get_policy()(obs)  # deterministic mean action
        got = module(obs["actor"])
        assert got.shape == (8, 29) and meta["weights"] == "float32"
        torch.testing.assert_close(got, expect, atol=1e-6, rtol=1e-6)  # the export keeps its weights in fp32
        plain = torch.jit.load(str(state_run / "export" / "policy.pt"))  # ... and runs without load_policy
        assert torch.equal(plain(obs["actor"]), got)


def test_resume_continues_iterations_and_optimiser(state_run, tmp_path):
    """Resume, under a wall-clock budget that is spent after the first iteration (not the 1000)."""
    run = tmp_path / "resumed"
    shutil.copytree(state_run, run)
    with open(run / "curve.csv") as f:  # the run had gone on past its last checkpoint, then crashed
        lines = f.read().splitlines()
    (run / "curve.csv").write_text("\n".join([*lines, "3" + lines[-1][1:], "4" + lines[-1][1:]]) + "\n")
    train("link_cbf_state.yaml", [*TINY, _amp(), "train.max_iterations=1000", "train.max_minutes=1e-6"],
          run_dir=str(run), resume=str(run / "latest.pt"))
    ckpt = torch.load(run / "latest.pt", weights_only=False)
    assert ckpt["iter"] == 2 and (run / "model_3.pt").is_file()
    with open(run / "curve.csv") as f:  # the unsaved iterations' rows gave way to the ones trained again
        curve = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in curve] == [1, 2, 3]
    assert curve[2]["train_seconds"] != curve[1]["train_seconds"]
    before = torch.load(state_run / "latest.pt", weights_only=False)
    assert ckpt["optimizer_state_dict"]["state"][0]["step"] > before["optimizer_state_dict"]["state"][0]["step"]


def test_camera_config_trains(tmp_path):
    train("none_fixedcam.yaml", [*TINY, _amp(), "train.max_iterations=1"], run_dir=str(tmp_path))
    meta = json.loads((tmp_path / "export" / "policy.json").read_text())
    assert meta["obs_dim"] == 960 and meta["frame_offsets"] == [0, 3, 8, 18]
    module, _ = load_policy(tmp_path / "export")
    assert module(torch.zeros(2, 960)).shape == (2, 29)


def test_bad_training_input(tmp_path):
    with pytest.raises(ConfigError, match="evaluation-only"):
        train("joint_cbf_state.yaml", [*TINY, "env.barrier=joint_cbf_filter"], run_dir=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        train("none_state.yaml", TINY, run_dir=str(tmp_path), resume=str(tmp_path / "nope.pt"))


@pytest.mark.long
def test_two_processes_with_gloo(tmp_path):
    """torchrun --nproc_per_node=2 pacman-train … on the CPU: one iteration, rank 0 writes and
    prints alone (the header and the iteration line once, not once per process). torchrun's own
    ``torchelastic_*`` folders go to a temporary folder of the test's, removed after it (they
    were left in /tmp at every run). Long (about 35 s beside another test): three fresh processes
    (torchrun and its two ranks), each importing torch and Warp."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1", TMPDIR=str(tmp))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533",
           shutil.which("pacman-train"), "--config", "none_state.yaml", "--run-dir", str(tmp_path / "run"),
           "--set", *TINY, _amp(), "train.max_iterations=1", "env.num_envs=4"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
        left = list(tmp.glob("torchelastic_*"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert left, "torchrun wrote its torchelastic_* folders elsewhere (into /tmp?)"
    assert (tmp_path / "run" / "latest.pt").is_file()
    assert len(list((tmp_path / "run").glob("events.out.tfevents*"))) == 1  # only rank 0 logs
    assert proc.stdout.count("pacman-train none_state.yaml: PPO on cpu") == 1, proc.stdout
    assert proc.stdout.count("iteration 1/1  ") == 1, proc.stdout


def test_walk_policy_trains_on_commands(tmp_path):
    """configs/walk.yaml: proprioception only (384 inputs) with non-zero commands."""
    from pacman_rl.config import load_config
    from pacman_rl.envs.walk import WalkEnv

    env = WalkEnv(load_config("walk.yaml", ["device=cpu", "env.num_envs=64"]))
    assert env.get_observations()["actor"].shape == (64, 384)
    cmd = env.layout["command"]
    assert env.get_observations()["actor"][:, cmd.start : cmd.stop].abs().sum() > 0
    assert (env.commands == 0).all(-1).float().mean() < 0.5
    train("walk.yaml", [*TINY, "train.max_iterations=1"], run_dir=str(tmp_path))
    meta = json.loads((tmp_path / "export" / "policy.json").read_text())
    assert meta["perception"] == "none" and meta["obs_dim"] == 384


def _ppo_batch_terms(alg, batch) -> tuple[torch.Tensor, torch.Tensor]:
    """What PPO's losses are made of, per sample of one stored minibatch under ``alg``'s models:
    the value prediction and the probability ratio of the stored actions."""
    alg.actor(batch.observations, stochastic_output=True)
    log_prob = alg.actor.get_output_log_prob(batch.actions)
    values = alg.critic(batch.observations)
    return values, torch.exp(log_prob - batch.old_actions_log_prob.squeeze(-1))


def test_compact_resume_round_trips(tmp_path):
    """Train 2 iterations and save; resume from ``resume.pt`` into a fresh run: the next
    iteration's actions, and what its PPO losses are made of (per-sample values and probability
    ratios of the stored actions), match the uninterrupted run's on the same rollout up to the
    file's rounding (the actor's weights exact, from the fp32 export; its action std in fp16, the
    critic in int8 with per-row scales). (The optimiser state is not in the file: the update's
    later minibatch steps differ by Adam's fresh moments.)"""
    from pacman_rl.config import load_config
    from pacman_rl.envs.dodge import DodgeEnv
    from pacman_rl.rl.train import RESUME_LIMIT_BYTES, PacmanRunner, rsl_rl_config

    torch.manual_seed(0)  # the policy's action noise
    cfg = load_config("link_cbf_state.yaml", [*TINY, "train.amp=false", "train.max_iterations=2"])
    env_a = DodgeEnv(cfg)
    run_a = PacmanRunner(env_a, rsl_rl_config(cfg, env_a), log_dir=str(tmp_path / "a"), device="cpu", cfg=cfg)
    run_a.learn(2)
    resume = tmp_path / "a" / "resume.pt"
    assert resume.stat().st_size < RESUME_LIMIT_BYTES
    env_b = DodgeEnv(cfg)
    run_b = PacmanRunner(env_b, rsl_rl_config(cfg, env_b), log_dir=None, device="cpu", cfg=cfg)
    run_b.load(str(resume))
    assert run_b.current_learning_iteration == 1 and run_b.logger.tot_timesteps == run_a.logger.tot_timesteps
    assert run_b.alg.learning_rate == run_a.alg.learning_rate
    # the next iteration's rollout, collected once by the uninterrupted run
    alg_a, alg_b = run_a.alg, run_b.alg
    obs = env_a.get_observations()
    with torch.inference_mode():
        for _ in range(cfg.train.num_steps_per_env):
            mean_a, mean_b = alg_a.get_policy()(obs), alg_b.get_policy()(obs)
            torch.testing.assert_close(mean_b, mean_a, atol=1e-6, rtol=0)  # the fp32 export's weights
            obs, rew, done, extras = env_a.step(alg_a.act(obs))
            alg_a.process_env_step(obs, rew, done, extras)
        alg_a.compute_returns(obs)
    batch = next(alg_a.storage.mini_batch_generator(1, 1))
    with torch.no_grad():
        (values_b, ratios_b), (values_a, ratios_a) = _ppo_batch_terms(alg_b, batch), _ppo_batch_terms(alg_a, batch)
    print(f"resumed values within {float((values_b - values_a).abs().max()):.2e}, "
          f"ratios within {float((ratios_b - ratios_a).abs().max()):.2e}")
    torch.testing.assert_close(ratios_b, ratios_a, rtol=1e-2, atol=1e-3)  # the action std in fp16
    torch.testing.assert_close(values_b, values_a, rtol=0, atol=1e-2)  # the int8 critic
    ckpt = torch.load(resume, weights_only=False)
    assert "optimizer_state_dict" not in ckpt and ckpt["critic_state_dict"]["mlp.0.weight"]["int8"].dtype == torch.int8
    # the policy's weights are not repeated: they are the fp32 export's, written with it
    assert "mlp.0.weight" in ckpt["acting_export"]["entries"] and "mlp.0.weight" not in ckpt["actor_state_dict"]
    export = tmp_path / "a" / "export" / "policy.pt"
    assert torch.jit.load(str(export)).state_dict()["mlp.0.weight"].dtype == torch.float32
    from pacman_rl.rl.checkpoint import read_checkpoint

    export.rename(export.with_suffix(".moved"))
    with pytest.raises(FileNotFoundError, match="keep resume.pt and export/ together"):
        read_checkpoint(resume)
    (tmp_path / "a" / "export" / "model_1" / "policy.pt").rename(export)  # another checkpoint's export
    with pytest.raises(ValueError, match="not the export written with it"):
        read_checkpoint(resume)



def test_the_rl_package_keeps_one_concern_per_module():
    """rsl-rl's layout: the runner in one module, one per learner, the checkpoint format apart, no
    module over 400 lines; the names tests and scripts import from ``rl.train`` still come from there."""
    from pacman_rl.rl import checkpoint, console, learners, runner
    from pacman_rl.rl import train as entry

    rl = Path(entry.__file__).parent
    sizes = {p.name: len(p.read_text().splitlines()) for p in rl.glob("*.py")}
    assert max(sizes.values()) <= 400, sizes
    assert entry.PacmanRunner is runner.PacmanRunner and entry.rsl_rl_config is learners.rsl_rl_config
    assert entry.compact_checkpoint is checkpoint.compact_checkpoint and entry.CURVE_FIELDS is console.CURVE_FIELDS
    for name in ("train", "amp_config", "learning_curve_values", "RESUME_LIMIT_BYTES", "env_options", "CPU_WORLDS",
                 "_Progress"):
        assert hasattr(entry, name), name
