#!/usr/bin/env bash
# Unpack what scripts/gpu_job.sh brought back and publish the named runs.
#
#   bash scripts/unpack_gpu.sh FILES_DIR [--if-better] [NAME[:DEST] ...]
#
# Every NAME.tgz (and NAME_snapshots.tgz) of FILES_DIR is extracted into runs/gpu_back/NAME/. Each
# NAME given is then published, overwriting in place: DEST/{resume.pt, export/policy.pt,
# export/policy.json, eval.json (removed where the run has none)}, and DEST/curve.csv.gz: the run's
# learning curve, appended to the published one where the run went on from it (it resumed from the
# published resume.pt on a fresh machine, so it carries only its own rows), gzipped to stay small. A
# run whose resume.pt does not go with its export is not published. DEST is policies/DEST where it names a cell (default:
# policies/NAME; e.g. link_cbf_fixedcam_student:link_cbf_fixedcam), or a path where it holds a '/'
# (e.g. results/gpu_twin/link_cbf_fixedcam_rl). With --if-better a run with an evaluation is only
# published where it dodged more of the 100 seeded reset throws (fewer falls on a tie) than the
# eval.json already there; a run without one (the walk policy) is always published.
set -euo pipefail
src=${1:?FILES_DIR}; shift
if_better=0
[[ ${1:-} == --if-better ]] && { if_better=1; shift; }
for t in "$src"/*.tgz; do
  [[ -e $t ]] || continue
  n=$(basename "$t" .tgz)
  [[ $n == *_snapshots ]] || rm -rf "runs/gpu_back/$n"  # only what this call brought back
  n=${n%_snapshots}
  mkdir -p "runs/gpu_back/$n" && tar xzf "$t" -C "runs/gpu_back/$n"
done
score() {  # "successes falls" of a result.json / eval.json, or nothing
  [[ -f $1 ]] && python3 -c "import json, sys; r = json.load(open(sys.argv[1])); h, f = r['hits'], r['falls']; \
print(sum(not a and not b for a, b in zip(h, f)), sum(f))" "$1"
}
for arg in "$@"; do
  n=${arg%%:*}; dest=${arg#*:}
  [[ $dest == */* ]] || dest=policies/$dest
  d=runs/gpu_back/$n
  [[ -f $d/export/policy.pt && -f $d/resume.pt ]] || { echo "no export and resume.pt for $n in $src" >&2; exit 1; }
  PYTHONPATH=${PYTHONPATH:-src} python3 -c "import sys; from pacman_rl.rl.checkpoint import read_checkpoint; \
read_checkpoint(sys.argv[1])" "$d/resume.pt" || { echo "$n: resume.pt and export/ do not belong together" >&2; exit 1; }
  if [[ $if_better == 1 && -f $d/eval/result.json && -f $dest/eval.json ]]; then
    read -r new_s new_f <<< "$(score "$d/eval/result.json")"; read -r old_s old_f <<< "$(score "$dest/eval.json")"
    if (( new_s < old_s || (new_s == old_s && new_f >= old_f) )); then
      echo "kept $dest: $n dodged $new_s/100 ($new_f falls), the published one $old_s/100 ($old_f falls)"; continue
    fi
  fi
  mkdir -p "$dest/export"
  cp "$d/export/policy.pt" "$d/export/policy.json" "$dest/export/"
  cp "$d/resume.pt" "$dest/resume.pt"
  [[ -f $d/eval/result.json ]] || rm -f "$dest/eval.json"  # an evaluation of another policy is none of this one's
  [[ -f $d/curve.csv ]] && python3 - "$dest/curve.csv.gz" "$d/curve.csv" <<'PY'
import csv, gzip, io, sys
from pathlib import Path
published, run = Path(sys.argv[1]), Path(sys.argv[2])
old = list(csv.DictReader(io.StringIO(gzip.decompress(published.read_bytes()).decode()))) if published.is_file() else []
new = list(csv.DictReader(open(run, newline="")))
# the run goes on from the published curve (it resumed from the published resume.pt), or it is another run
continues = bool(old and new) and int(new[0]["iteration"]) > 1
by_iteration = {int(r["iteration"]): r for r in (old if continues else [])}
by_iteration.update({int(r["iteration"]): r for r in new})  # a row written twice (a resumed save): the last
rows = [by_iteration[k] for k in sorted(by_iteration)]
fields = list(new[0]) if new else list(old[0])
out = io.StringIO()
writer = csv.DictWriter(out, fieldnames=fields, extrasaction="ignore")
writer.writeheader()
writer.writerows(rows)
tmp = published.with_name(published.name + ".tmp")
tmp.write_bytes(gzip.compress(out.getvalue().encode(), 9, mtime=0))
tmp.replace(published)
PY
  [[ -f $d/curve.csv ]] && python3 scripts/plot_curves.py "$(basename "$dest")=$dest/curve.csv.gz" --out "$dest/curve.png" >/dev/null
  [[ -f $d/eval/result.json ]] && cp "$d/eval/result.json" "$dest/eval.json"
  echo "published $n into $dest ($(du -sh "$dest" | cut -f1)$( [[ -f $d/eval/result.json ]] && echo ", $(score "$d/eval/result.json" | awk '{ print $1 "/100 dodged, " $2 " falls" }')"))"
done
