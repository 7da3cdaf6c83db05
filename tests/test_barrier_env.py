"""Barrier modes inside DodgeEnv: which target is executed, the reward rows, and +filter on a statue."""

from __future__ import annotations

import pytest
import torch
from conftest import cpu_config
from test_env import _replay

from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.envs.launcher import seeded_throws
from pacman_rl.robot import g1


def _close_throws(env):
    th = seeded_throws(env.num_envs, seed=4)
    _replay(env, th, delay=0.02)


def test_joint_cbf_trains_with_the_projection_and_the_filter_evaluates_with_it():
    """joint_cbf executes q + v*·Δt while training (the release's), like joint_cbf_filter at
    evaluation; with ``barriers.filter_in_training=false`` it executes the policy's own target."""
    unfiltered = DodgeEnv(cpu_config(2, "env.barrier=joint_cbf", "env.barriers.filter_in_training=false"))
    trained = DodgeEnv(cpu_config(2, "env.barrier=joint_cbf"))
    filtered = DodgeEnv(cpu_config(2, "env.barrier=joint_cbf_filter"))
    for env in (unfiltered, trained, filtered):
        _close_throws(env)
    actions = torch.zeros(2, 29)
    q_default = torch.tensor(g1.DEFAULT_JOINT_POS, dtype=torch.float32)
    acted = {id(trained): False, id(filtered): False}
    for _ in range(20):
        for env in (unfiltered, trained, filtered):
            env.step(actions)
        assert torch.allclose(unfiltered.sim.target[:, :29], q_default.expand(2, -1))
        for env in (trained, filtered):
            jc = env.joint_cbf
            expect = torch.where(jc.acting.unsqueeze(-1), jc.target, q_default.expand(2, -1))
            torch.testing.assert_close(env.sim.target[:, :29], expect)
            acted[id(env)] |= bool(jc.acting.any())
            assert (jc.r_correction <= 0).all() and (jc.r_buffer <= 0).all()
    assert all(acted.values()), "the projection should act while a ball closes in"


def test_reward_rows_per_barrier_mode():
    rows = {mode: set(DodgeEnv(cpu_config(2, f"env.barrier={mode}"))._reward_terms)
            for mode in ("none", "link_cbf", "joint_cbf")}
    assert "link_cbf" in rows["link_cbf"] and "link_cbf" not in rows["none"]
    assert {"link_cbf", "joint_cbf_correction", "joint_cbf_buffer"} <= rows["joint_cbf"]  # the release keeps 0.27
    assert not {"joint_cbf_correction", "joint_cbf_buffer"} & (rows["none"] | rows["link_cbf"])
    env = DodgeEnv(cpu_config(2, "env.barrier=link_cbf"), freeze_robot=True)
    _close_throws(env)
    seen = 0.0
    for _ in range(30):
        _, _, _, extras = env.step(torch.zeros(2, 29))
        seen = min(seen, extras["log"]["step_reward/link_cbf"].item())
    assert seen < 0.0  # a ball closing on the statue costs clearance reward


def _hits_within(env, steps: int) -> torch.Tensor:
    """(N,) the ball hit the robot within ``steps`` control steps (a fall first is not a hit)."""
    hit = torch.zeros(env.num_envs, dtype=torch.bool)
    fell = torch.zeros_like(hit)
    for _ in range(steps):
        env.step(torch.zeros(env.num_envs, 29))
        hit |= env.last_hit & ~fell
        fell |= env.last_fall
    return hit


@pytest.mark.long
def test_the_statue_survives_few_frontal_throws_and_the_filter_is_hit_by_fewer():
    """The default pose held frozen against the 100 seeded frontal throws: ≈ 4 % survive (SPEC §10;
    each world's first throw latched as hit, or its ball's live time over without one). A
    zero-action robot under +filter is hit by fewer of the same throws than the statue, counted over
    the flights (0.9 s from the reset; the zero-action robot sags and falls later, after about
    1.5 s). Long (about 30 s): 100 worlds twice (the statue's one run serves both claims), because
    the margin is small (94 against 92 hits at the last run) and fewer throws would not tell the two
    apart."""
    n = 100
    throws = seeded_throws(n, seed=0)
    statue = DodgeEnv(cpu_config(n), freeze_robot=True)
    _replay(statue, throws)
    outcome = torch.full((n,), -1)
    hit_early = torch.zeros(n, dtype=torch.bool)
    for step in range(90):
        statue.step(torch.zeros(n, 29))
        if step < 45:
            hit_early |= statue.last_hit  # the statue never falls
        open_ = outcome < 0
        outcome[open_ & statue.last_hit] = 1
        outcome[open_ & ~statue.last_hit & statue.last_flight_end] = 0
        if step >= 45 and (outcome >= 0).all():
            break
    assert (outcome >= 0).all()
    survived = int((outcome == 0).sum())
    print(f"statue: {survived}/{n} throws survived = {100 * survived / n:.1f} %")
    assert 0 <= survived <= 15
    statue_hits = int(hit_early.sum())
    filtered = DodgeEnv(cpu_config(n, "env.barrier=joint_cbf_filter"))
    _replay(filtered, throws)
    filtered_hits = int(_hits_within(filtered, 45).sum())
    print(f"hit within 0.9 s: statue {statue_hits}/{n}, zero action + joint_cbf_filter {filtered_hits}/{n}")
    assert filtered_hits < statue_hits
