#!/usr/bin/env bash
# A CPU-budget smoke of the whole pipeline: train the three state-oracle cells and the walk policy
# (PPO + AMP, 64 worlds, 50 iterations each, ~6 min a cell on 2 cores), then run the grid in both
# regimes on 24 seeded throws (2 deployment rounds per world). Numbers from this are a pipeline
# check, not results: 50 CPU iterations do not train a dodge policy.
#
#   bash scripts/cpu_smoke_grid.sh [RUNS_DIR]        (default /tmp/runs_cpu)
set -euo pipefail
R=${1:-/tmp/runs_cpu}
mkdir -p "$R"
for c in none_state link_cbf_state joint_cbf_state walk; do
  pacman-train --config "$c.yaml" --set device=cpu env.num_envs=64 train.max_iterations=50 train.save_interval=25 \
    --run-dir "$R/$c/cpu50" > "$R/$c.log" 2>&1
done
pacman-eval --grid "$R" --regime both --throws 24 --rounds 2 --device cpu --out "$R/results"
