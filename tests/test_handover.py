"""Hand-over worlds in training (env.handover): a frozen walk policy holds the robot between throws,
the policy in training takes each throw from the step after its launch for the trial window, and
PPO learns only from the steps its policy acted."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import ConstPolicy, cpu_config

from pacman_rl.config import ConfigError, load_config
from pacman_rl.contract import actor_layout, policy_metadata
from pacman_rl.envs.dodge import TRIAL_STEPS, DodgeEnv

WALK_ACTION, POLICY_ACTION = -0.05, 0.05



@pytest.fixture(scope="module")
def walk_export(tmp_path_factory):
    """A walk policy's export (the 384-input layout, perception none) that always gives WALK_ACTION."""
    out = tmp_path_factory.mktemp("walk") / "export"
    out.mkdir()
    torch.jit.script(ConstPolicy(WALK_ACTION)).save(str(out / "policy.pt"))
    (out / "policy.json").write_text(json.dumps(policy_metadata(load_config("walk.yaml"), actor_layout(4, "none"),
                                                                384, 0)))
    return out


def _env(walk_export, n=3, *extra):
    cfg = cpu_config(n, "env.handover.fraction=1.0", f"env.handover.walk_policy={walk_export}",
                     "env.throws.standing_fraction=0.0", "env.throws.interval=[0.2,0.3]", "env.reference_init=0.0",
                     "env.reset_joint_noise=0.0", *extra)
    return DodgeEnv(cfg, freeze_robot=True)  # a frozen robot: the protocol, not the physics, is under test


def test_walk_policy_holds_the_robot_until_the_throw_then_the_policy_takes_it(walk_export):
    env = _env(walk_export)
    n = env.num_envs
    last = actor_layout(4, "state")["last_action"]
    executed, acted, launched, dones, obs_seen = [], [], [], [], []
    obs = env.get_observations()["actor"]
    for _ in range(TRIAL_STEPS + 40):
        obs_seen.append(obs.clone())
        td, _, done, extras = env.step(torch.full((n, 29), POLICY_ACTION))
        obs = td["actor"]
        executed.append(env.actions.clone())
        acted.append(extras["policy_acted"].clone())
        launched.append(env.launcher.launched.clone())
        dones.append(done.clone())
    executed, acted, launched, dones = (torch.stack(x) for x in (executed, acted, launched, dones))  # (T, N, ...)
    for w in range(n):
        fires = launched[:, w].nonzero().flatten().tolist()
        assert fires, "no throw in the first steps"
        k = fires[0]
        # before the first throw's flight the walk policy alone acts, from the episode's first step
        assert not acted[: k + 1, w].any() and torch.allclose(executed[: k + 1, w], torch.tensor(WALK_ACTION))
        # from the step after the launch the policy acts, for the trial window (or until a hit ends
        # the episode), then the walk policy again
        end = min(k + 1 + TRIAL_STEPS, k + 1 + int(dones[k:, w].nonzero()[0]) if dones[k:, w].any() else len(acted))
        assert acted[k + 1 : end, w].all() and torch.allclose(executed[k + 1, w], torch.tensor(POLICY_ACTION))
        if end < len(acted):
            assert not acted[end, w]
        # its first observation of the throw holds 4 frames of the walk policy's actions
        first = obs_seen[k + 1][w, last.start : last.stop]
        assert torch.allclose(first, torch.full_like(first, WALK_ACTION))
        # in the same episode, the next throw waits for the window's end plus the throw interval
        if len(fires) > 1 and not dones[k : fires[1], w].any():
            assert fires[1] - k >= TRIAL_STEPS + 0.2 / env.dt - 1


def test_walk_command_goes_home_and_eval_turns_handover_off(walk_export):
    env = _env(walk_export, 2)
    st = env._state()
    ahead = torch.stack([torch.cos(st["yaw"]), torch.sin(st["yaw"])], dim=-1)
    env.home_xy.copy_(st["pelvis_pos_w"][:, :2] + ahead)  # home 1 m ahead of the robot
    env.home_yaw.copy_(st["yaw"])
    env._update_commands(torch.ones(2, dtype=torch.bool))
    assert (env.commands[:, 0] > 0.3).all()  # the walk policy is walked toward home
    from pacman_rl.eval.benchmark import PolicyAdapter, eval_config

    assert eval_config(PolicyAdapter("statue"), 2, "cpu", 0).env.handover.fraction == 0.0


def test_handover_settings_fail_in_one_line(walk_export, tmp_path):
    with pytest.raises(ConfigError, match="env.handover.fraction = 0.5 needs env.handover.walk_policy"):
        load_config("link_cbf_state.yaml", ["env.handover.fraction=0.5"])
    with pytest.raises(ConfigError, match="PPO or DAgger"):
        load_config("link_cbf_state.yaml", ["env.handover.fraction=0.5", f"env.handover.walk_policy={walk_export}",
                                            "train.algorithm=sac"])
    with pytest.raises(FileNotFoundError, match="env.handover.walk_policy: no exported policy"):
        _env(tmp_path / "nothing_here", 2)
    state = tmp_path / "state"
    state.mkdir()
    torch.jit.script(ConstPolicy(0.0)).save(str(state / "policy.pt"))
    (state / "policy.json").write_text(json.dumps(policy_metadata(load_config("base.yaml"), actor_layout(4),
                                                                  390, 0)))
    with pytest.raises(ValueError, match="a walk policy has perception 'none', this one has 'state'"):
        _env(state, 2)


def test_ppo_learns_only_from_its_own_steps(walk_export):
    """One PPO iteration with hand-over worlds: the walk policy's steps get zero advantage, the
    policy's own steps advantages of mean 0 and std 1 (normalised over them alone)."""
    from pacman_rl.rl.train import PacmanRunner, rsl_rl_config

    cfg = load_config("link_cbf_state.yaml", [
        "device=cpu", "env.num_envs=6", "train.ppo.num_steps_per_env=40", "train.amp=false",
        "train.actor_hidden_dims=[32]", "train.critic_hidden_dims=[32]", "env.handover.fraction=0.5",
        f"env.handover.walk_policy={walk_export}", "env.throws.standing_fraction=0.0",
        "env.throws.interval=[0.1,0.2]", "env.randomization.enabled=false"])
    env = DodgeEnv(cfg)
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    assert type(runner.alg).__name__ == "PacmanPPO"
    runner.learn(1)
    acted, adv = runner.alg.acted.squeeze(-1), runner.alg.storage.advantages.squeeze(-1)
    assert acted.any() and (~acted).any()  # both kinds of steps in the rollout
    assert (adv[~acted] == 0).all()
    own = adv[acted]
    assert abs(float(own.mean())) < 1e-5 and abs(float(own.std()) - 1.0) < 1e-3
