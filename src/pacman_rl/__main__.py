"""``python -m pacman_rl train|eval|play ARGS``: the console scripts, for machines that run the
project from source (``PYTHONPATH=src``) rather than from an installed package."""

import sys

from pacman_rl.cli import eval_main, play_main, train_main

COMMANDS = {"train": train_main, "eval": eval_main, "play": play_main}

USAGE = """usage: python -m pacman_rl {train|eval|play} [ARGS]

  train   train a dodge (or walk) policy with PPO or SAC (+ AMP), distil one by DAgger, or continue a
          run (pacman-train)
  eval    the seeded dodge benchmark, one policy or the grid (pacman-eval)
  play    the 50 Hz deploy loop on a CPU MuJoCo robot or a G1 (pacman-play)

python -m pacman_rl COMMAND --help lists each command's flags."""

if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] in COMMANDS:
        COMMANDS[sys.argv[1]](sys.argv[2:])
    elif len(sys.argv) >= 2 and sys.argv[1] in ("-h", "--help"):
        print(USAGE)
    else:
        sys.exit(USAGE)
