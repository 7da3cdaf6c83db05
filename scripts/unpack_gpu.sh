#!/usr/bin/env bash
# Unpack what scripts/gpu_job.sh brought back and publish the named runs into policies/.
#
#   bash scripts/unpack_gpu.sh FILES_DIR [NAME[:CELL] ...]
#
# Every NAME.tgz (and NAME_snapshots.tgz) of FILES_DIR is extracted into runs/gpu_back/NAME/. Each
# NAME given is then published, overwriting in place: policies/CELL/{resume.pt, export/policy.pt,
# export/policy.json, curve.csv, eval.json} (CELL defaults to NAME, e.g. link_cbf_state_ppo:link_cbf_state
# publishes a plan's PPO run as the cell; the repository keeps no checkpoint series).
set -euo pipefail
src=${1:?FILES_DIR}; shift
for t in "$src"/*.tgz; do
  n=$(basename "$t" .tgz); n=${n%_snapshots}
  mkdir -p "runs/gpu_back/$n" && tar xzf "$t" -C "runs/gpu_back/$n"
done
for arg in "$@"; do
  n=${arg%%:*}; cell=${arg#*:}
  d=runs/gpu_back/$n; p=policies/$cell
  [[ -f $d/export/policy.pt ]] || { echo "no export for $n in $src" >&2; exit 1; }
  mkdir -p "$p/export"
  cp "$d/export/policy.pt" "$d/export/policy.json" "$p/export/"
  for f in resume.pt curve.csv; do [[ -f $d/$f ]] && cp "$d/$f" "$p/$f"; done
  [[ -f $d/eval/result.json ]] && cp "$d/eval/result.json" "$p/eval.json"
  du -sh "$p" | sed 's/^/published /'
done
