"""pacman_rl: perception-aware CBF-RL for whole-body safety of a Unitree G1 in dodgeball.

The package is organised along the data flow of one control step (see README.md):
``robot`` (the G1 facts), ``sim`` (scene and batched MuJoCo-Warp simulator), ``envs`` (throws,
rewards, the rsl-rl environment), ``rl``/``eval``/``deploy`` (training, benchmark, robot loop).
"""

from pathlib import Path

__version__ = "0.1.0"

PROJECT_ROOT = Path(__file__).resolve().parents[2]
"""Repository root (holds ``assets/``, ``configs/`` and ``motions/`` in a source checkout)."""

VERBOSE = False
"""Show library start-up messages (Warp's banner and CUDA-driver warning, rsl-rl's model summaries
and git notes): set by ``--verbose``; quiet by default."""
