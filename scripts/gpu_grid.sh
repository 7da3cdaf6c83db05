#!/usr/bin/env bash
# Train every cell of the perception × barrier grid and the walk policy at once on one GPU, each
# under the same wall-clock budget; run it again with the same RUNS_DIR to go on from each run's
# latest.pt (iteration count and optimisers continue).
#
#   bash scripts/gpu_grid.sh RUNS_DIR MINUTES [NUM_ENVS [CONFIG ...]]
#
# One process per run (CUDA MPS is started where the image has it, so that the runs' small kernels
# share the GPU instead of taking turns). Each stops and saves after the iteration that crosses
# MINUTES (train.max_minutes, counted from the process start); a run still alive GRACE_S (default
# 180) seconds later is killed, keeping its last checkpoint (every 50 iterations). Per run: RUNS_DIR/<config>/train.log.
# Prints one line per run: config, exit status, iterations done, seconds.
# Then `pacman-eval --grid RUNS_DIR --regime both` evaluates the grid.
set -uo pipefail
runs=${1:?RUNS_DIR}; minutes=${2:?MINUTES}; envs=${3:-4096}
shift $(( $# < 3 ? $# : 3 ))
configs=${*:-none_state link_cbf_state joint_cbf_state none_fixedcam link_cbf_fixedcam joint_cbf_fixedcam \
none_gimbal link_cbf_gimbal joint_cbf_gimbal walk}
py=${PYTHON:-python3}
if command -v nvidia-cuda-mps-control >/dev/null 2>&1; then
  nvidia-cuda-mps-control -d 2>/dev/null  # fails harmlessly where a daemon already runs
  if pgrep -f nvidia-cuda-mps-control >/dev/null && $py -c "import torch; torch.zeros(1, device='cuda')" 2>/dev/null; then
    echo "CUDA MPS on"
  else
    echo quit | nvidia-cuda-mps-control 2>/dev/null; echo "CUDA MPS unavailable: runs take turns on the GPU"
  fi
fi
kill_after=$(awk -v m="$minutes" -v g="${GRACE_S:-180}" 'BEGIN { printf "%d", 60 * m + g }')
declare -A pid started
for c in $configs; do
  mkdir -p "$runs/$c"
  resume=(); [[ -f $runs/$c/latest.pt ]] && resume=(--resume "$runs/$c/latest.pt")
  started[$c]=$(date +%s)
  timeout "$kill_after" $py -m pacman_rl train --config "$c" --run-dir "$runs/$c" "${resume[@]}" \
    --set "env.num_envs=$envs" train.max_iterations=1000000 "train.max_minutes=$minutes" train.save_interval=50 \
    >>"$runs/$c/train.log" 2>&1 &
  pid[$c]=$!
done
for c in $configs; do
  wait "${pid[$c]}"; rc=$?
  it=$(grep -o '"iteration": [0-9]*' "$runs/$c/export/policy.json" 2>/dev/null | grep -o '[0-9]*$' || echo -1)
  echo "$c rc=$rc iterations=$(( it + 1 )) seconds=$(( $(date +%s) - started[$c] ))"
  [[ $rc == 0 ]] || tail -5 "$runs/$c/train.log" | sed "s/^/  $c: /"
done
