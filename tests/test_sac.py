"""SAC (rsl-rl-lib 6.1) through the project's runner: it learns where PPO does not in the same env
steps, time-outs bootstrap from the terminal observation while hits end the return, the AMP
style reward of every sampled batch comes from the current discriminator, resume round trips,
every cell trains with it, and resume files stay under their limit for every cell and learner."""

from __future__ import annotations

import io
import json

import pytest
import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from pacman_rl.config import load_config
from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.rl.train import RESUME_LIMIT_BYTES, PacmanRunner, compact_checkpoint, env_options, rsl_rl_config, train

TINY_SAC = ["device=cpu", "env.num_envs=8", "train.algorithm=sac", "train.sac.num_steps_per_env=2",
            "train.sac.updates_per_step=1", "train.sac.batch_size=32", "train.sac.replay_per_world=32",
            "train.save_interval=1", "train.actor_hidden_dims=[32,16]", "train.critic_hidden_dims=[32,16]",
            "train.amp.hidden_dims=[32,16]", "train.amp.pairs_per_step=1"]


# ---------------------------------------------------------------------------- learning


class PointReach(VecEnv):
    """A 2-D point mass (a damped double integrator) pushed toward a random goal; reward −|p − goal|
    per step, 50-step episodes that end by time-out. Torch only: it runs in seconds."""

    def __init__(self, num_envs: int, seed: int):
        self.num_envs, self.num_actions, self.device, self.cfg = num_envs, 2, "cpu", {}
        self.max_episode_length, self.amp, self.action_reach = 50, False, [1.0, 1.0]
        self.gen = torch.Generator().manual_seed(seed)
        self.episode_length_buf = torch.zeros(num_envs, dtype=torch.long)
        self.pos, self.vel, self.goal = (torch.zeros(num_envs, 2) for _ in range(3))
        self._reset(torch.ones(num_envs, dtype=torch.bool))

    def _reset(self, mask):
        draw = lambda: 2 * torch.rand(self.num_envs, 2, generator=self.gen) - 1  # noqa: E731
        m = mask[:, None]
        self.pos, self.vel, self.goal = (torch.where(m, draw(), self.pos), torch.where(m, 0.0, self.vel),
                                         torch.where(m, draw(), self.goal))
        self.episode_length_buf.masked_fill_(mask, 0)

    def get_observations(self):
        x = torch.cat([self.pos, self.vel, self.goal - self.pos], dim=-1)
        return TensorDict({"actor": x, "privileged": x[:, :0]}, batch_size=[self.num_envs])

    def step(self, actions):
        self.vel = 0.9 * self.vel + 0.1 * actions.clamp(-1, 1)
        self.pos = self.pos + 0.1 * self.vel
        self.episode_length_buf += 1
        reward = -(self.pos - self.goal).norm(dim=-1)
        done = self.episode_length_buf >= self.max_episode_length
        final = self.get_observations()
        self._reset(done)
        return self.get_observations(), reward, done, {"time_outs": done.clone(), "final_obs": final, "log": {}}


def _episode_return(policy, seed: int = 1) -> float:
    env = PointReach(256, seed)
    obs, total = env.get_observations(), torch.zeros(256)
    with torch.no_grad():
        for _ in range(env.max_episode_length):
            obs, reward, _, _ = env.step(policy(obs))
            total += reward
    return float(total.mean())


def _learn(overrides: list[str], env_steps: int) -> float:
    torch.manual_seed(0)
    env = PointReach(64, seed=0)
    cfg = load_config("none_state.yaml", ["device=cpu", "train.amp=false", "train.actor_hidden_dims=[64,64]",
                                          "train.critic_hidden_dims=[64,64]", *overrides])
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    runner.learn(env_steps // (env.num_envs * cfg.train.num_steps_per_env))
    return _episode_return(runner.alg.get_policy())


@pytest.mark.long
def test_sac_learns_a_control_task_that_ppo_does_not_in_the_same_env_steps():
    """10 000 env steps of the point-reach task: SAC's deterministic policy gets within reach of
    the goals, PPO's and random actions do not (measured: SAC −28, PPO −54, random −54, standing
    still −53; PPO needs ~10× the steps)."""
    threshold = -35.0
    rand = _episode_return(lambda obs: 2 * torch.rand(obs.batch_size[0], 2) - 1)
    still = _episode_return(lambda obs: torch.zeros(obs.batch_size[0], 2))
    sac = _learn(["train.algorithm=sac", "train.sac.num_steps_per_env=1", "train.sac.updates_per_step=8",
                  "train.sac.batch_size=256", "train.sac.replay_per_world=2000",
                  "train.sac.num_warmup_transitions=1000"], 10_000)
    ppo = _learn(["train.ppo.num_steps_per_env=24"], 10_000)
    print(f"point reach, 10k env steps: SAC {sac:.1f}, PPO {ppo:.1f}, random {rand:.1f}, still {still:.1f}")
    assert max(rand, still) < threshold and ppo < threshold < sac


# ---------------------------------------------------------------------------- bootstrapping


def test_a_time_out_bootstraps_from_its_terminal_observation_and_a_hit_does_not():
    """A frozen robot in two worlds: world 0 stands ball-free until its episode times out, world 1
    is hit by a ball first. The env hands over the terminal observation of both (``final_obs``,
    not the reset one); SAC stores it as the next state, marks only the hit terminal, and so the
    time-out's critic target bootstraps (γ · next value) while the hit's is its reward alone."""
    cfg = load_config("none_state.yaml", [*TINY_SAC[:1], "env.num_envs=2", *TINY_SAC[2:], "train.amp=false",
                                          "env.randomization.enabled=false", "env.episode_length_s=1.0",
                                          "env.throws.standing_fraction=1", "train.sac.num_return_steps=1"])
    env = DodgeEnv(cfg, freeze_robot=True, **env_options(cfg))
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    alg = runner.alg
    env.episode_length_buf[1] = -30  # world 1 times out later than world 0
    throws = seeded_throws(2, seed=0)
    throws.launch_pos[1] = torch.tensor([2.2, 0.0, 1.0])
    throws.aim[1] = torch.tensor([0.0, 0.0, 0.9])
    throws.flight_time[:] = 0.5
    throws.up[:] = False
    env.launch(torch.tensor([False, True]), throws)
    obs = env.get_observations()
    ended = {}
    with torch.inference_mode():
        for _ in range(80):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            slot = alg.storage.step
            alg.process_env_step(obs, rewards, dones, extras)
            for w in dones.nonzero().flatten().tolist():
                if w not in ended:
                    ended[w] = (slot, bool(extras["time_outs"][w]), extras["final_obs"][w].clone(), obs[w].clone())
            if len(ended) == 2:
                break
    assert set(ended) == {0, 1}
    slot0, timeout0, final0, reset0 = ended[0]
    slot1, timeout1, final1, reset1 = ended[1]
    assert timeout0 and not timeout1  # world 0 timed out, world 1 was hit
    storage = alg.storage
    assert not storage.terminated[slot0, 0] and storage.terminated[slot1, 1]
    for w, slot, final, reset in ((0, slot0, final0, reset0), (1, slot1, final1, reset1)):
        stored = storage.next_observations["actor"][slot, w]
        assert torch.equal(stored, final["actor"]) and not torch.equal(stored, reset["actor"])
    # the library's targets for the two stored transitions
    from rsl_rl.algorithms.sac import _Batch

    pick = lambda td: torch.stack([td[slot0, 0], td[slot1, 1]])  # noqa: E731
    batch = _Batch(observations=storage.observations[torch.tensor([slot0, slot1]), torch.tensor([0, 1])],
                   actions=pick(storage.actions), rewards=pick(storage.rewards),
                   next_observations=storage.next_observations[torch.tensor([slot0, slot1]), torch.tensor([0, 1])],
                   bootstrap_discounts=alg._discounts[1] * ~pick(storage.terminated))
    with torch.no_grad():
        next_actions, log_probs = alg._sample_actions(batch.next_observations)
        outputs = [c(batch.next_observations, alg._normalize_actions(next_actions)) for c in alg.target_critics]
        target = alg._compute_target(outputs, batch, alg.log_alpha.exp() * log_probs)
        target_value = (target * alg._bin_values).sum(-1)
        reward_only = alg._project(torch.softmax(outputs[0], -1), batch.rewards, torch.zeros(2), torch.zeros(2))
    assert batch.bootstrap_discounts.tolist() == [pytest.approx(cfg.train.sac.gamma), 0.0]
    torch.testing.assert_close(target[1], reward_only[1])  # the hit: its reward, nothing after
    assert not torch.allclose(target[0], reward_only[0])  # the time-out: reward + γ · value of the final state
    print(f"targets: time-out {float(target_value[0]):.3f}, hit {float(target_value[1]):.3f}")


# ---------------------------------------------------------------------------- AMP with SAC


def test_sampled_style_reward_comes_from_the_current_discriminator():
    cfg = load_config("link_cbf_state.yaml", [*TINY_SAC, "env.num_envs=4", "train.amp=true"])
    env = DodgeEnv(cfg, **env_options(cfg))
    runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
    alg = runner.alg
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(6):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)

    def sampled():
        torch.manual_seed(7)  # the same windows every call
        return alg.storage.sample(16, length=3)

    first, again = sampled(), sampled()
    torch.testing.assert_close(first.rewards, again.rewards)  # deterministic given the discriminator
    window = alg.storage.window  # (slots, N, 1 + 2F): task part, s, s′
    task_share = cfg.train.amp.task_share
    with torch.no_grad():
        for p in alg.amp.discriminator.mlp.parameters():
            p.add_(0.05 * torch.randn_like(p))
    changed = sampled()
    assert not torch.allclose(changed.rewards, first.rewards)
    # the sampled per-step reward is the stored task part + the style of the current discriminator
    torch.manual_seed(7)
    rewards, alg.storage.rewards = alg.storage.rewards, window
    raw = super(type(alg.storage), alg.storage).sample(16, length=3).rewards
    alg.storage.rewards = rewards
    style = (1 - task_share) * cfg.env.rewards.amp_style * alg.amp.discriminator.style_reward(raw[..., 1:])
    torch.testing.assert_close(changed.rewards, raw[..., 0] + style)


# ---------------------------------------------------------------------------- resume and smoke


def test_sac_resume_round_trips(tmp_path):
    """Train 3 SAC iterations, resume from ``latest.pt`` (exact) and from ``resume.pt`` (the actor
    from the fp32 export, critics in int8, target critics rebuilt as copies of the critics, no optimiser
    state): counters, temperature and networks come back."""
    run = tmp_path / "run"
    train("link_cbf_state.yaml", [*TINY_SAC, "train.amp=true", "train.max_iterations=3"], run_dir=str(run))
    cfg = load_config("link_cbf_state.yaml", [*TINY_SAC, "train.amp=true"])
    env = DodgeEnv(cfg, **env_options(cfg))
    obs = env.get_observations()
    full = torch.load(run / "latest.pt", weights_only=False)
    runners = {}
    for name in ("latest.pt", "resume.pt"):
        runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
        runner.load(str(run / name))
        runners[name] = runner
        alg = runner.alg
        assert runner.iterations_done == 3 and alg.num_env_steps == full["num_env_steps"] == 3 * 2
        assert alg.num_critic_updates == full["num_critic_updates"]
        assert alg.log_alpha.item() == pytest.approx(full["log_alpha"].item())
    exact, compact = runners["latest.pt"].alg, runners["resume.pt"].alg
    with torch.no_grad():
        torch.testing.assert_close(compact.get_policy()(obs), exact.get_policy()(obs), atol=2e-3, rtol=0)
        actions = exact.get_policy()(obs)
        for c_exact, c_compact, t_compact in zip(exact.critics, compact.critics, compact.target_critics):
            q_exact, q_compact = c_exact(obs, actions), c_compact(obs, actions)
            torch.testing.assert_close(q_compact, q_exact, atol=5e-2, rtol=0)  # int8 logits
            torch.testing.assert_close(t_compact(obs, actions), q_compact)  # rebuilt as copies
    assert (run / "resume.pt").stat().st_size < RESUME_LIMIT_BYTES
    # and it trains on: one more iteration from the compact file
    train("link_cbf_state.yaml", [*TINY_SAC, "train.amp=true", "train.max_iterations=4"], run_dir=str(run),
          resume=str(run / "resume.pt"))
    assert torch.load(run / "latest.pt", weights_only=False)["iter"] == 3


def test_a_resume_file_of_rsl_rl_5_5_loads(tmp_path):
    """``tests/data/resume_rsl55_link_cbf_state.pt``: a compact resume file written by this project
    on rsl-rl-lib 5.5.1 (format 1, every weight in fp16, the old flat ``train`` section) continues."""
    from pathlib import Path

    old = Path(__file__).parent / "data" / "resume_rsl55_link_cbf_state.pt"
    sets = ["device=cpu", "env.num_envs=4", "train.ppo.num_steps_per_env=4", "train.max_iterations=3",
            "train.actor_hidden_dims=[32,16]", "train.critic_hidden_dims=[32,16]", "train.amp.hidden_dims=[32,16]",
            "train.amp.pairs_per_step=1", "train.save_interval=1"]
    train("link_cbf_state.yaml", sets, run_dir=str(tmp_path / "run"), resume=str(old))
    ckpt = torch.load(tmp_path / "run" / "latest.pt", weights_only=False)
    assert ckpt["iter"] == 2 and ckpt["counters"]["env_steps"] == 3 * 4 * 4


CELLS = ["none_state", "link_cbf_fixedcam", "joint_cbf_gimbal"]
"""Every perception and every barrier once (a Latin square of the 3 × 3 grid: what SAC sees of a
cell is its observation, set by the perception, and its barrier terms; test_recipe.py trains all
nine cells with PPO)."""


@pytest.mark.parametrize("cell", CELLS)
def test_every_perception_and_barrier_trains_with_sac_and_its_resume_files_fit(cell, tmp_path):
    """A CPU smoke run of grid cells with SAC + AMP (8 worlds, 3 iterations: past the warm-up,
    so SAC and discriminator updates run), then the compact resume file of the cell at its full
    network sizes (512-256-128 actor and critics, the 1024-512-256 discriminator) for both
    learners: under 5 MiB."""
    run = tmp_path / "run"
    train(f"{cell}.yaml", [*TINY_SAC, "train.max_iterations=3", "train.sac.num_warmup_transitions=16"],
          run_dir=str(run))
    assert (run / "export" / "policy.pt").is_file() and (run / "resume.pt").is_file()
    sizes = {}
    for algorithm in ("ppo", "sac"):
        cfg = load_config(f"{cell}.yaml", ["device=cpu", "env.num_envs=2", f"train.algorithm={algorithm}",
                                           "train.sac.replay_per_world=8"])
        env = DodgeEnv(cfg, **env_options(cfg))
        runner = PacmanRunner(env, rsl_rl_config(cfg, env), log_dir=None, device="cpu", cfg=cfg)
        saved = {**runner.alg.save(), "iter": 0}
        buffer = io.BytesIO()
        torch.save(compact_checkpoint(saved), buffer)
        sizes[algorithm] = buffer.tell()
    print(f"{cell}: resume.pt at full size: PPO {sizes['ppo']:,} B, SAC {sizes['sac']:,} B")
    assert max(sizes.values()) < RESUME_LIMIT_BYTES


def test_sac_with_symmetry_trains_and_a_sac_teacher_distils(tmp_path):
    """SAC with the left-right mirror augmentation (``train.sac.symmetry``) trains past its
    warm-up; its export (the deterministic squashed mean) teaches a fixed-camera student by
    DAgger like a PPO teacher does."""
    teacher = tmp_path / "teacher"
    train("link_cbf_state.yaml", [*TINY_SAC, "train.amp=false", "train.sac.symmetry=true", "train.max_iterations=3",
                                  "train.sac.num_warmup_transitions=16"], run_dir=str(teacher))
    ckpt = torch.load(teacher / "latest.pt", weights_only=False)
    assert ckpt["num_critic_updates"] > 0  # updates ran, on mirrored batches too
    student = tmp_path / "student"
    train("link_cbf_fixedcam.yaml", ["device=cpu", "env.num_envs=4", "train.amp=false", "train.max_iterations=2",
                                     "train.distill.num_steps_per_env=4", "train.actor_hidden_dims=[32,16]",
                                     f"train.distill.teacher={teacher}"], run_dir=str(student))
    meta = json.loads((student / "export" / "policy.json").read_text())
    assert meta["algorithm"] == "dagger" and meta["perception"] == "fixed_camera"
