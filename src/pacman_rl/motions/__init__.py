"""Reference motions for the AMP style reward (SPEC §9): format, importers, generator, features.

- ``clip``: the native ``.npz`` clip (``MotionClip``), validation, resampling, FK, velocities;
- ``importers``: the two G1 CSV layouts (also ``python -m pacman_rl.motions import``);
- ``generate``: the project's own clips by keyframed whole-body IK (``scripts/make_motions.py``);
- ``plausibility``: the per-clip physical checks and their thresholds;
- ``preview``: contact-sheet PNGs;
- ``features``: ``amp_features`` (shared with the environment) and ``MotionLibrary`` (torch).

Importing the package loads only ``clip`` (NumPy + MuJoCo); ``features`` pulls in torch.
"""

from pacman_rl.motions.clip import ClipError, MotionClip

__all__ = ["ClipError", "MotionClip"]
