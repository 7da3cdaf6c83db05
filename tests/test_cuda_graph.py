"""On a CUDA machine: the captured whole-step graph computes what the eager step computes."""

from __future__ import annotations

import pytest
import torch

from pacman_rl.config import load_config
from pacman_rl.envs.dodge import DodgeEnv

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@cuda
@pytest.mark.parametrize("perception, extra", [("state", ()), ("fixed_camera", ()), ("gimbal", ()),
                                               ("state", ("env.ball_source=estimator",)),  # its own noise stream
                                               ("gimbal", ("env.gimbal_aim=tracker",))])
def test_graph_step_matches_eager(perception, extra):
    cfg = load_config("base.yaml", ["device=cuda", "env.num_envs=64", f"env.perception={perception}",
                                    "env.throws.interval=[0.1,0.3]", "env.camera.randomize=false", *extra])
    graph, eager = DodgeEnv(cfg, cuda_graph=True), DodgeEnv(cfg, cuda_graph=False)
    gen = torch.Generator(device="cuda").manual_seed(0)
    launched = 0
    for _ in range(12):
        actions = 0.2 * torch.randn(64, 29, device="cuda", generator=gen)
        obs_g, rew_g, done_g, ext_g = graph.step(actions)
        obs_e, rew_e, done_e, ext_e = eager.step(actions)
        launched += int(ext_e["log"]["dodge/throws"].item())
        # contact order in mjwarp is not deterministic, so allow float round-off growth
        torch.testing.assert_close(obs_g["actor"], obs_e["actor"], atol=2e-3, rtol=1e-3)
        torch.testing.assert_close(rew_g, rew_e, atol=1e-4, rtol=1e-3)
        assert torch.equal(done_g, done_e)
    assert graph._graph is not None and launched > 0
