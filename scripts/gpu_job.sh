#!/usr/bin/env bash
# One GPU job that fits the lending limits (10 min a command, at most 8 files of 16 MiB back under
# $OUT): train the runs of PLAN at once (CUDA MPS where the image has it, so their small kernels
# share the GPU), each for MINUTES of wall clock (train.max_minutes, env build and kernel
# compilation included), evaluate each on the GPU on 100 seeded reset throws, and keep under $OUT
# one tarball per run (resume.pt, export/, curve.csv, the evaluation, the log's tail). The
# tarballs are refreshed every 30 s while training, so a call cut off at its limit still returns
# the last checkpoint written.
#
#   bash scripts/gpu_job.sh PLAN MINUTES [WORLDS]        (WORLDS default 8192)
#
# PLAN: a file, one run per line: NAME CONFIG [KEY=VALUE ...] (config overrides; `src=DIR` runs
# that line with the package found in DIR instead of ./src, e.g. an older checkout for a
# before/after comparison; `from=FILE` is the resume file a new run starts from, e.g. a published
# cell to fine-tune). Each run goes on from runs/gpu/NAME/latest.pt where an earlier call on this
# machine left one, else from policies/NAME/resume.pt where the repository has one (a run published
# under its own name goes on from there), else from its `from=` file. Unpack the results here with
# scripts/unpack_gpu.sh.
#
# Short calls: a lent machine can be taken back mid-call, and then nothing of that call comes
# back, so each call trains a few minutes and the next call on the warm machine goes on from
# runs/gpu/ (kept there between calls). Warp's kernel cache lives in /tmp (WARP_CACHE_PATH), which
# a warm machine keeps too, so only its first call compiles. The job prints each run's start-up
# (process start to its first iteration: env build, kernel load or compilation, graph capture).
set -uo pipefail
plan=${1:?PLAN file}; minutes=${2:?MINUTES}; worlds=${3:-8192}
out=${OUT:-gpu_out}; runs=runs/gpu; save_every=${SAVE_EVERY:-25}
mkdir -p "$out" "$runs"; out=$(cd "$out" && pwd)
base_path=${PYTHONPATH:-}
source "$(dirname "$0")/gpu_env.sh"
# the GPU's memory in use every 10 s, all processes together (the peak goes in the note)
nvidia-smi --query-gpu=timestamp,memory.used --format=csv,noheader -l 10 > "$out/gpu_memory.csv" 2>/dev/null &
mem_pid=$!

names=(); declare -A pid cfg sets src from ready lines_before
while read -r name config rest; do
  [[ -z ${name:-} || $name == \#* ]] && continue
  names+=("$name"); cfg[$name]=$config; src[$name]=src; sets[$name]=""; from[$name]=""
  for kv in $rest; do
    if [[ $kv == src=* ]]; then src[$name]=${kv#src=}
    elif [[ $kv == from=* ]]; then from[$name]=${kv#from=}
    else sets[$name]+=" $kv"; fi
  done
done < "$plan"

pack() {  # per run: NAME.tgz (and with SNAPSHOTS=1 NAME_snapshots.tgz: every export/model_* the run keeps:
  # the newest train.keep_checkpoints, 2 by default; put train.keep_checkpoints=0 on a plan line for all), each
  # written to a temporary name and renamed
  for n in "${names[@]}"; do
    local d=$runs/$n files=()
    # mid-save (the export is written before resume.pt): leave this run for the next round
    [[ -f $d/resume.pt && $d/export/policy.pt -nt $d/resume.pt ]] && continue
    [[ -f $d/train.log ]] && tail -c 20000 "$d/train.log" > "$d/train.tail"
    for f in resume.pt export/policy.pt export/policy.json curve.csv eval/result.json train.tail; do
      [[ -e $d/$f ]] && files+=("$f")
    done
    for f in "$d"/events.out.tfevents*; do [[ -e $f ]] && files+=("${f#"$d"/}"); done
    [[ ${#files[@]} -gt 0 ]] || continue
    tar czf "$out/$n.tgz.tmp" -C "$d" "${files[@]}" 2>/dev/null && mv "$out/$n.tgz.tmp" "$out/$n.tgz"
    if [[ ${SNAPSHOTS:-0} == 1 ]] && compgen -G "$d/export/model_*" >/dev/null; then
      (cd "$d" && tar czf "$out/${n}_snapshots.tgz.tmp" --exclude='*.tmp' export/model_*) && \
        mv "$out/${n}_snapshots.tgz.tmp" "$out/${n}_snapshots.tgz"
    fi
  done
}

kill_after=$(awk -v m="$minutes" 'BEGIN { printf "%d", 60 * m + 60 }')
started=$(date +%s)
for n in "${names[@]}"; do
  d=$runs/$n; mkdir -p "$d"
  resume=()
  if [[ -f $d/latest.pt ]]; then resume=(--resume "$d/latest.pt")
  elif [[ -f policies/$n/resume.pt ]]; then resume=(--resume "policies/$n/resume.pt")
  elif [[ -n ${from[$n]} ]]; then resume=(--resume "${from[$n]}"); fi
  rm -rf "$d/eval"  # this call's evaluation, or none: never the last call's beside a newer policy
  [[ -f $d/train.log ]] && echo "---- call at $(date -u +%H:%M:%S) UTC" >> "$d/train.log"
  lines_before[$n]=0; [[ -f $d/train.log ]] && lines_before[$n]=$(wc -l < "$d/train.log")
  echo "start $n: ${cfg[$n]} ${resume[*]:-from scratch}${sets[$n]} (package from ${src[$n]})"
  PYTHONPATH="$PWD/${src[$n]}:$base_path" timeout -k 60 "$kill_after" $py -m pacman_rl train --config "${cfg[$n]}" \
    --run-dir "$d" "${resume[@]}" --set "env.num_envs=$worlds" train.max_iterations=1000000 \
    "train.max_minutes=$minutes" "train.save_interval=$save_every" ${sets[$n]} >>"$d/train.log" 2>&1 &
  pid[$n]=$!
done
# start-up of each run: seconds from its launch to its first iteration line in this call
up=0; packed=$(date +%s)
while [[ $up -lt ${#names[@]} ]] && pgrep -P $$ -f "pacman_rl train" >/dev/null; do
  for n in "${names[@]}"; do
    [[ -n ${ready[$n]:-} ]] && continue
    if grep -q '^iteration ' < <(tail -n +$(( ${lines_before[$n]} + 1 )) "$runs/$n/train.log" 2>/dev/null); then
      ready[$n]=$(( $(date +%s) - started )); up=$(( up + 1 )); echo "start-up $n: ${ready[$n]} s to its first iteration"
    elif ! kill -0 "${pid[$n]}" 2>/dev/null; then
      ready[$n]=failed; up=$(( up + 1 )); echo "start-up $n: ended before its first iteration"
    fi
  done
  (( $(date +%s) - packed >= 30 )) && { pack; packed=$(date +%s); }  # a slow start-up holds back no run's results
  sleep 2
done
while pgrep -P $$ -f "pacman_rl train" >/dev/null; do sleep 30; pack; done
for n in "${names[@]}"; do
  wait "${pid[$n]}"; rc=$?
  its=$(grep -o '"iterations": [0-9]*' "$runs/$n/export/policy.json" 2>/dev/null | grep -o '[0-9]*$' || echo 0)
  echo "trained $n: rc=$rc iterations=$its after $(( $(date +%s) - started )) s"
  [[ $rc == 0 ]] || tail -3 "$runs/$n/train.log" | sed "s/^/  $n: /"
done
pack
evals=()
for n in "${names[@]}"; do  # the evaluations at once (one small env each)
  [[ -f $runs/$n/export/policy.pt ]] || continue
  grep -q '"perception": "none"' "$runs/$n/export/policy.json" && continue  # a walk policy: no throws to dodge
  (PYTHONPATH="$PWD/${src[$n]}:$base_path" $py -m pacman_rl eval --policy "$runs/$n/export" --throws 100 --seed 0 \
    --regime reset --device "${EVAL_DEVICE:-cuda}" --out "$runs/$n/eval" 2>&1 | tail -1 | sed "s/^/eval $n: /") &
  evals+=($!)
done
[[ ${#evals[@]} -gt 0 ]] && wait "${evals[@]}"
pack
kill "$mem_pid" 2>/dev/null
peak=$(awk -F', ' '{ gsub(/ MiB/, "", $2); if ($2 > m) m = $2 } END { print m + 0 }' "$out/gpu_memory.csv" 2>/dev/null)
echo "peak GPU memory in use (nvidia-smi, every 10 s): ${peak:-?} MiB"
echo "job done after $(( $(date +%s) - started )) s"
