#!/usr/bin/env bash
# How many training runs to put on one GPU at once: total env steps/s of K runs side by side under
# CUDA MPS, for each K, each run a short real training run (PPO + AMP, its own worlds and seed).
#
#   bash scripts/gpu_mps_bench.sh [CONFIG] [WORLDS] [ITERATIONS] [K ...]   (defaults: link_cbf_fixedcam.yaml 4096 10 1 3 5)
#
# A run's rate is taken from its curve.csv over its iterations after the third (start-up, kernel
# compilation and graph capture left out): env steps over wall-clock seconds. The K runs start
# together, so their measured windows overlap; their sum is the GPU's total. Prints one table row
# per K and writes it to $OUT/mps_bench.csv. Each run is stopped after RUN_LIMIT s (default 170), so
# 1 + 3 + 5 runs fit one 10-minute call once Warp's kernels are cached; on a machine's first call
# (kernels to compile) measure K=1 alone, then 3 5 in the next call.
set -uo pipefail
config=${1:-link_cbf_fixedcam.yaml}; worlds=${2:-4096}; iters=${3:-10}; shift $(( $# < 3 ? $# : 3 ))
counts=("$@"); [[ ${#counts[@]} -gt 0 ]] || counts=(1 3 5)
out=${OUT:-gpu_out}; mkdir -p "$out"
source "$(dirname "$0")/gpu_env.sh"
bench=/tmp/mps_bench; rm -rf "$bench"
echo "K,per_run_env_steps_per_s,total_env_steps_per_s,total_vs_one" > "$out/mps_bench.csv"
one=""
for k in "${counts[@]}"; do
  pids=()
  for i in $(seq 1 "$k"); do
    d=$bench/k${k}_$i
    mkdir -p "$d"
    timeout -k 20 "${RUN_LIMIT:-170}" $py -m pacman_rl train --config "$config" --run-dir "$d" --set "env.num_envs=$worlds" \
      "train.max_iterations=$iters" train.save_interval=100000 "seed=$i" > "$d/train.log" 2>&1 &
    pids+=($!)
  done
  wait "${pids[@]}"
  rates=$(for i in $(seq 1 "$k"); do
    $py - "$bench/k${k}_$i/curve.csv" <<'PY'
import csv, sys
try:
    rows = list(csv.DictReader(open(sys.argv[1])))
    a, b = rows[2], rows[-1]
    print(f"{(float(b['env_steps']) - float(a['env_steps'])) / (float(b['wall_seconds']) - float(a['wall_seconds'])):.0f}")
except (OSError, IndexError, ZeroDivisionError):  # the run did not get past its third iteration
    print(0)
PY
  done)
  total=$(echo "$rates" | awk '{ s += $1 } END { print s }')
  per=$(echo "$rates" | awk '{ s += $1 } END { printf "%.0f", s / NR }')
  [[ -z $one && $total != 0 ]] && one=$total
  ratio=$(awk -v t="$total" -v o="${one:-0}" 'BEGIN { if (o > 0) printf "%.2f", t / o; else print "n/a" }')
  echo "$k,$per,$total,$ratio" >> "$out/mps_bench.csv"
  echo "K=$k runs at once: $per env steps/s per run, $total in all ($ratio x one run)"
done
