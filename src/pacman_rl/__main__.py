"""``python -m pacman_rl train|eval|play ARGS``: the console scripts, for machines that run the
project from source (``PYTHONPATH=src``) rather than from an installed package."""

import sys

from pacman_rl.cli import eval_main, play_main, train_main

COMMANDS = {"train": train_main, "eval": eval_main, "play": play_main}

if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        sys.exit(f"usage: python -m pacman_rl {{{'|'.join(COMMANDS)}}} [ARGS]")
    COMMANDS[sys.argv[1]](sys.argv[2:])
