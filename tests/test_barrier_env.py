"""Barrier modes inside DodgeEnv: which target is executed, the reward rows, and +filter on a statue."""

from __future__ import annotations

import torch
from conftest import cpu_config
from test_env import _outcomes, _replay

from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.robot import g1


def _close_throws(env):
    th = seeded_throws(env.num_envs, seed=4)
    _replay(env, th, delay=0.02)


def test_joint_cbf_executes_the_policy_target_and_the_filter_does_not():
    guided = DodgeEnv(cpu_config(2, "env.barrier=joint_cbf"))
    filtered = DodgeEnv(cpu_config(2, "env.barrier=joint_cbf_filter"))
    for env in (guided, filtered):
        _close_throws(env)
    actions = torch.zeros(2, 29)
    q_default = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32)
    acted = False
    for _ in range(20):
        guided.step(actions)
        filtered.step(actions)
        assert torch.allclose(guided.sim.ctrl[:, :29], q_default.expand(2, -1))
        jc = filtered.joint_cbf
        expect = torch.where(jc.acting.unsqueeze(-1), jc.target, q_default.expand(2, -1))
        torch.testing.assert_close(filtered.sim.ctrl[:, :29], expect)
        acted |= bool(jc.acting.any())
        assert (jc.r_correction <= 0).all() and (jc.r_buffer <= 0).all()
    assert acted, "the projection should act while a ball closes in"


def test_reward_rows_per_barrier_mode():
    rows = {mode: set(DodgeEnv(cpu_config(2, f"env.barrier={mode}"))._reward_terms)
            for mode in ("none", "link_cbf", "joint_cbf")}
    assert "link_cbf" in rows["link_cbf"] and "link_cbf" not in rows["none"] | rows["joint_cbf"]
    assert {"joint_cbf_correction", "joint_cbf_buffer"} <= rows["joint_cbf"]
    assert not {"joint_cbf_correction", "joint_cbf_buffer"} & (rows["none"] | rows["link_cbf"])
    env = DodgeEnv(cpu_config(2, "env.barrier=link_cbf"), freeze_robot=True)
    _close_throws(env)
    seen = 0.0
    for _ in range(30):
        _, _, _, extras = env.step(torch.zeros(2, 29))
        seen = min(seen, extras["log"]["step_reward/link_cbf"].item())
    assert seen < 0.0  # a ball closing on the statue costs clearance reward


def test_filter_raises_statue_survival():
    """A zero-action robot under +filter survives more of the 100 seeded throws than the frozen statue."""
    n = 100
    throws = seeded_throws(n, seed=0)
    statue = DodgeEnv(cpu_config(n), freeze_robot=True)
    _replay(statue, throws)
    statue_ok = int((_outcomes(statue) == 0).sum())
    filtered = DodgeEnv(cpu_config(n, "env.barrier=joint_cbf_filter"))
    _replay(filtered, throws)
    filtered_ok = int((_outcomes(filtered) == 0).sum())
    print(f"statue: {statue_ok}/{n} survived; zero action + joint_cbf_filter: {filtered_ok}/{n} survived")
    assert filtered_ok > statue_ok
