"""Shared fixtures: tiny CPU worlds. Warp compiles its kernels once per machine (~1 min, cached)."""

from __future__ import annotations

import os

import pytest
import torch

from pacman_rl.config import load_config
from pacman_rl.sim.scene import SceneIndex, build_model

if "PYTEST_XDIST_WORKER" in os.environ:
    # ``-n 2`` on the 2-core machine: one torch thread per worker, not a thread per core in each
    # of them (the tests' tensors are tiny; two workers of two threads each contend for the cores)
    torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """The ``long`` tests first, the others in their order: ``-n 2 --dist worksteal`` hands each
    worker half the list and the idle one then takes from the other's end, so with the long tests
    at the start the two workers finish within a short test of each other (a long test left for
    the end ran alone for its whole length)."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


def pytest_collection_finish(session):
    """Once every test module is imported: move what the imports allocated (torch, Warp's kernel
    objects, sympy, ...: a few million objects) out of the garbage collector's reach
    (``gc.freeze``). Each full collection then scans only what the tests allocate, not the whole
    heap again: the ones Python runs on its own during the tests, and the five that pytest runs at
    the end of each worker (for unraisable exceptions), which took about 4 s of a worker's time."""
    import gc

    gc.collect()
    gc.freeze()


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


def run_cli(capsys, *args):
    """``python -m pacman_rl ARGS`` in this process (the imports already paid: a fresh interpreter
    costs several seconds of them): a namespace with its exit code (``returncode``) and its output
    (``stdout``, ``stderr``), as ``subprocess.run(..., capture_output=True, text=True)`` gives them.
    For what a command decides and prints; start-up and signals need a process of their own."""
    import types

    from pacman_rl import cli

    entry = {"train": cli.train_main, "eval": cli.eval_main, "play": cli.play_main}[args[0]]
    capsys.readouterr()
    try:
        entry([str(a) for a in args[1:]])
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    out = capsys.readouterr()
    return types.SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)


class LinearPolicy(torch.nn.Module):
    """A scriptable stand-in policy for deploy tests: tanh of a fixed random (seed 0) linear map
    of the observation, ``scale`` times a standard normal, to the 29 actions."""

    def __init__(self, dim: int, scale: float):
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.weight = torch.nn.Parameter(scale * torch.randn(29, dim, generator=gen))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(obs @ self.weight.t())


class ConstPolicy(torch.nn.Module):
    """A scriptable stand-in policy that gives the same action, ``value`` on every joint, for
    every observation (the hand-over tests tell the walk policy's steps from the dodge policy's)."""

    def __init__(self, value: float):
        super().__init__()
        self.register_buffer("action", torch.full((29,), value))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.action.expand(obs.shape[0], 29) + 0.0 * obs[:, :1]
