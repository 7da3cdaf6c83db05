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
    from pacman_rl.eval.trials import PolicyAdapter, eval_config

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


class _ScriptedEnv:
    """A stand-in for ``DodgeEnv`` in the deployment regime: no physics, the robot stays at its
    station, and a fall comes at the control steps of ``falls_at`` (a recovery fall: the world is
    respawned, as the env's auto-reset does). Hits never come."""

    def __init__(self, cfg, cuda_graph=None, falls_at=()):
        from tensordict import TensorDict

        n = cfg.env.num_envs
        self.num_envs, self.device, self.dt, self.num_actor_obs = n, torch.device("cpu"), 0.02, 390
        self.home_xy, self.commands = torch.zeros(n, 2), torch.zeros(n, 3)
        self.last_hit = torch.zeros(n, dtype=torch.bool)
        self.last_fall = torch.zeros(n, dtype=torch.bool)
        self.falls_at, self.t = set(falls_at), 0
        self._obs = TensorDict({"actor": torch.zeros(n, 390)}, batch_size=[n])

    def get_observations(self):
        return self._obs

    def _state(self):
        n = self.num_envs
        return {"pelvis_pos_w": torch.zeros(n, 3), "yaw": torch.zeros(n)}

    def step(self, actions):
        self.t += 1
        self.last_fall = torch.full((self.num_envs,), self.t in self.falls_at)
        return self._obs, None, self.last_fall.clone(), {}

    def launch(self, mask, throws):
        pass


def test_a_throw_after_a_recovery_fall_is_a_respawn_throw_and_the_handover_figure_leaves_it_out(monkeypatch):
    """Deployment regime, one world, 3 throws: the first from the clean spawn (respawn), the second
    after the walk policy walked the robot back (hand-over), a recovery fall between the second and
    the third throw, so the third is a respawn throw; the hand-over figure counts the second alone."""
    from conftest import ConstPolicy

    import pacman_rl.envs.dodge as dodge_module
    from pacman_rl.eval.deployment import SETTLE_DEPLOY_STEPS, run_deployment_regime
    from pacman_rl.eval.trials import PolicyAdapter

    class _Const(PolicyAdapter):
        def __init__(self):
            self.spec, self.module, self.meta, self.perception = "const", ConstPolicy(0.0), {}, "state"
            self.barrier_filter, self.ball_source, self.gimbal_aim, self.freeze = False, "truth", "oracle", False

        def check_input(self, obs_dim):
            pass

    # throw k is launched after the hold; its trial is TRIAL_STEPS, then 0.5 s until "passed", then the
    # (instant) walk back: the second trial ends before step 2 × (50 + 120) + 25 + 50 = 415
    between_second_and_third = 2 * (SETTLE_DEPLOY_STEPS + TRIAL_STEPS) + 30
    monkeypatch.setattr(dodge_module, "DodgeEnv",
                        lambda cfg, cuda_graph=None: _ScriptedEnv(cfg, falls_at=(between_second_and_third,)))
    result = run_deployment_regime(_Const(), _Const(), worlds=1, rounds=3, device="cpu", handover="throw")
    assert result.starts == ["respawn", "handover", "respawn"]
    assert result.up == [True, False, True] and result.extra["recovery_falls"] == 1
    assert result.successes == 3
    split = result.split()
    assert split["handover"] == (1, 1) and split["respawn"] == (2, 2)
    line = result.summary()
    assert "| hand-over 1/1 = 100.0% [20.7, 100.0] (UP 0/0 DOWN 1/1)" in line and "| respawn 2/2" in line
    assert "| recovery falls 1" in line
    assert result.record()["split"]["handover"] == {"successes": 1, "throws": 1}
    # on the true ball the switch hands over at the launch: the dodge policy acts from each trial's first step
    assert result.extra["takeover_steps"] == [0, 0, 0] and "taken over" not in line


def test_the_summary_gives_the_takeover_delay_where_the_switch_waits_for_the_estimate():
    from pacman_rl.eval.trials import Result

    steps = [0, 4, 6, 10, -1, 3]
    result = Result("p", "deployment", [False] * 6, [False] * 6, {"takeover_steps": steps, "dt": 0.02},
                    up=[True, True, False, False, True, False], starts=["respawn"] + ["handover"] * 5)
    # hand-over throws: 4, 6, 10, never, 3 -> taken 3, 4, 6, 10 (median the upper middle: 6 -> 120 ms)
    assert result.summary().endswith("| taken over after 120 ms median, 200 ms p90 (UP 80, DOWN 120), never 1")


@pytest.fixture(scope="module")
def walk_pool(tmp_path_factory):
    """Two walk exports that give different constant actions (a pool of two)."""
    out = []
    for k, value in enumerate((-0.05, -0.02)):
        d = tmp_path_factory.mktemp(f"walk{k}") / "export"
        d.mkdir()
        torch.jit.script(ConstPolicy(value)).save(str(d / "policy.pt"))
        (d / "policy.json").write_text(json.dumps(policy_metadata(load_config("walk.yaml"), actor_layout(4, "none"),
                                                                  384, 0)))
        out.append(d)
    return out


def test_each_handover_episode_draws_its_walk_policy_from_the_pool(walk_pool):
    cfg = cpu_config(8, "env.handover.fraction=1.0", f"env.handover.walk_policy=[{walk_pool[0]},{walk_pool[1]}]",
                     "env.throws.standing_fraction=0.0", "env.throws.interval=[1.0,1.5]", "env.reference_init=0.0",
                     "seed=3")
    assert cfg.env.handover.walk_policy == (str(walk_pool[0]), str(walk_pool[1]))
    env = DodgeEnv(cfg, freeze_robot=True)
    assert len(env.walk_policies) == 2
    picks = env.walk_index.clone()
    assert set(picks.tolist()) == {0, 1}  # both members drawn across 8 worlds (seed 3)
    env.step(torch.full((8, 29), POLICY_ACTION))
    expected = torch.where(picks == 0, -0.05, -0.02)
    acted = env.walk_acting.clone()
    assert torch.allclose(env.actions[:, 0], expected) and not acted.logical_not().any()
    # a new episode draws again, from the same pool
    before = env.walk_index.clone()
    env._reset(torch.ones(8, dtype=torch.bool))
    assert env.walk_index.shape == before.shape and env.walk_index.max() <= 1


def test_wandering_handover_worlds_walk_on_random_commands_until_the_throw(walk_pool):
    cfg = cpu_config(6, "env.handover.fraction=1.0", f"env.handover.walk_policy={walk_pool[0]}",
                     "env.handover.wander_fraction=1.0", "env.throws.standing_fraction=0.0",
                     "env.throws.interval=[3.0,4.0]", "env.reference_init=0.0", "env.walk.still_fraction=0.0",
                     "env.walk.resample_time=[0.2,0.3]")
    env = DodgeEnv(cfg, freeze_robot=True)
    assert env.wander_world.all()
    lo = torch.tensor([cfg.env.walk.lin_vel_x[0], cfg.env.walk.lin_vel_y[0], cfg.env.walk.ang_vel_z[0]])
    hi = torch.tensor([cfg.env.walk.lin_vel_x[1], cfg.env.walk.lin_vel_y[1], cfg.env.walk.ang_vel_z[1]])
    seen = []
    for _ in range(40):  # 0.8 s, before any throw: the walk policy acts on its wandering command
        env.step(torch.zeros(6, 29))
        assert env.walk_acting.all()
        assert torch.equal(env.commands, env.random_command)
        assert ((env.commands >= lo) & (env.commands <= hi)).all()
        seen.append(env.commands.clone())
    changes = sum(int((a != b).any(-1).sum()) for a, b in zip(seen, seen[1:]))
    assert changes >= 6 * 2  # held 0.2–0.3 s: every world has had new commands
    # a wandering world's station moves to where its throw found the robot
    for _ in range(200):
        env.step(torch.zeros(6, 29))
        if env.launcher.launched.any():
            break
    fired = env.launcher.launched
    assert fired.any()
    st = env._state()
    assert torch.allclose(env.home_xy[fired], st["pelvis_pos_w"][fired, :2], atol=1e-5)


def test_on_the_estimate_the_deployment_regime_hands_over_when_the_robot_sees_the_throw():
    """``--ball-source estimator``: the switch decides from the head camera's estimate, as the
    robot's would: the walk policy keeps the robot after the launch until the estimate is a live
    track (at least ``min_frames`` frames), then the dodge policy takes over at once."""
    from pacman_rl.config import EstimatorCfg
    from pacman_rl.eval.deployment import run_deployment_regime
    from pacman_rl.eval.trials import PolicyAdapter

    log = []
    result = run_deployment_regime(PolicyAdapter("policies/link_cbf_state/export", ball_source="estimator"),
                                   PolicyAdapter("results/walk_cpu/export", "none"), worlds=1, rounds=2,
                                   device="cpu", log=log, walk_max_steps=25)
    assert result.n == 2
    live, weight = [e[0] for e in log], [e[4] for e in log]
    launches = [i for i in range(1, len(live)) if live[i] and not live[i - 1]]
    assert len(launches) == 2
    for k in launches:
        took = next(j for j in range(k, len(weight)) if weight[j] >= 1.0)
        assert took - k >= EstimatorCfg().min_frames - 1  # not before the estimate has a track
        assert weight[k - 1] == 0.0  # the walk policy until then
