"""AMP: the discriminator separates the reference clips from random joint motion; style reward;
(s, s′) pairs never straddle an episode reset."""

from __future__ import annotations

import numpy as np
import torch
from conftest import cpu_config

from pacman_rl.envs.dodge import DodgeEnv
from pacman_rl.motions.clip import MotionClip
from pacman_rl.motions.features import MotionLibrary, clip_transitions
from pacman_rl.rl.amp import AMPDiscriminator, PairBuffer
from pacman_rl.robot import g1
from pacman_rl.sim.scene import SceneIndex, build_model


def _random_motion(frames: int, seed: int) -> torch.Tensor:
    """(s, s′) pairs of random joint motion: a smoothed random walk within the joint limits, base still."""
    rng = np.random.default_rng(seed)
    lo, hi = SceneIndex.from_model(build_model()).joint_range.T
    steps = rng.normal(0, 0.08, (frames, g1.NUM_JOINTS)).cumsum(0)
    q = np.clip(g1.DEFAULT_JOINT_POS + steps, lo, hi)
    root = np.tile([0.0, 0.0, 0.76], (frames, 1))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (frames, 1))
    return clip_transitions(MotionClip.from_joint_trajectory(50.0, root, quat, q))


def test_discriminator_separates_clips_from_random_motion():
    torch.manual_seed(0)
    library = MotionLibrary()
    fake = torch.cat([_random_motion(300, s) for s in range(4)])
    disc = AMPDiscriminator(library.pairs.shape[1], hidden_dims=(128, 64))
    opt = torch.optim.Adam(disc.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(150):
        expert = library.sample(256, gen)
        policy = fake[torch.randint(0, len(fake), (256,), generator=gen)]
        out = disc.loss(expert, policy)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        disc.normalizer.update(torch.cat([expert, policy]))
    disc.eval()
    held_out = _random_motion(300, 99)
    with torch.no_grad():
        accuracy = 0.5 * ((disc(library.sample(2000, gen)) > 0).float().mean() + (disc(held_out) < 0).float().mean())
    print(f"discriminator accuracy on held-out pairs: {accuracy:.3f}")
    assert accuracy > 0.9
    style = disc.style_reward(torch.cat([library.sample(64, gen), held_out[:64]]))
    assert (style >= 0).all() and (style <= 1).all()
    assert style[:64].mean() > style[64:].mean()


def test_replay_buffer_keeps_the_latest_pairs():
    buf = PairBuffer(5, 2, "cpu")
    buf.insert(torch.arange(8.0).reshape(4, 2))
    buf.insert(torch.arange(8.0, 12.0).reshape(2, 2))
    assert buf.size == 5 and sorted(buf.data[:, 0].tolist()) == [2.0, 4.0, 6.0, 8.0, 10.0]


def test_amp_pairs_do_not_straddle_a_reset():
    env = DodgeEnv(cpu_config(2, "env.episode_length_s=0.1", "env.throws.standing_fraction=1"), amp_features=True)
    prev = env.get_observations()["amp"].clone()
    for _ in range(5):
        obs, _, done, extras = env.step(0.5 * torch.ones(2, 29))
        if done.all():
            break
        prev = obs["amp"].clone()
    assert done.all()  # time-out at the 5th step
    s_next, first = extras["amp_next"], obs["amp"]
    assert not torch.allclose(s_next, first)  # the pair's s′ is the last state, not the new episode's first
    pos = slice(0, 3 * len(g1.AMP_KEY_BODIES))  # key-body positions in the torso frame
    assert (s_next[:, pos] - prev[:, pos]).abs().max() < 0.05  # s′ continues the old episode (one 20 ms step)
