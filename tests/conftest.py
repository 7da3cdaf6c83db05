"""Shared fixtures: tiny CPU worlds. Warp compiles its kernels once per machine (~1 min, cached)."""

from __future__ import annotations

import pytest

from pacman_rl.config import load_config
from pacman_rl.sim.scene import SceneIndex, build_model


def cpu_config(num_envs: int = 2, *overrides: str):
    """The base config on the CPU with ``num_envs`` worlds and extra ``key=value`` overrides.

    Physics and proprioceptive randomisation start off (tests of observations, physics and
    barriers read clean state); a test of the randomisation turns it on with
    ``env.randomization.enabled=true``."""
    return load_config("base.yaml", ["device=cpu", f"env.num_envs={num_envs}", "env.randomization.enabled=false",
                                     *overrides])


@pytest.fixture(scope="session")
def model():
    return build_model()


@pytest.fixture(scope="session")
def index(model):
    return SceneIndex.from_model(model)
