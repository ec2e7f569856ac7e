#!/usr/bin/env bash
# The GPU results run of the BEV study (BEV semantic occupancy, python/uno/configs/bev/medium.yaml): the four medium
# world models of docs/results/synthetic_medium (UnO, Unbalanced UnO, Free-Space- and Depth-Rendering: 1500
# steps of batch 1, same data and schedule) are the pre-trainings; on one GPU, side by side, UnO fine-tuned and
# frozen, ImplicitO and MP3 from scratch at 1, 10, 100, 1000 and all labelled frames (Fig. 3), and each
# pre-training fine-tuned frozen on 100 frames (Table 2's BEV columns); every run early-stopped on the labelled
# validation logs, then evaluated on the main grid (0.4 m over 80 m x 80 m, t = 0, 0.5, ..., 3 s). Run from the
# repository root:   bash docs/results/bev_medium/run.sh [OUT]        (OUT default runs/bev_medium)
# CKPT (default runs/m/ckpt) holds the world models' evaluation checkpoints (uno.pt, unbalanced.pt,
# free_space_rendering.pt, depth_rendering.pt); they are copied to OUT/pretrain/<method>/checkpoint.pt.
# Every job stops cleanly at its first validation once MINUTES (default 7) have passed since the jobs
# started, and the same command run again on the same OUT goes on (finished runs are skipped, the others
# resume from their checkpoints); JOBS (default 8) runs at a time;
# the report (OUT/bev_results.md, .json, fig3_bev_map.png) covers whatever has finished.
# INSTALL=0 skips the install (WHEEL=path installs a wheel built before instead of building).
set -euo pipefail
OUT=${1:-runs/bev_medium}
CKPT=${CKPT:-runs/m/ckpt}
MINUTES=${MINUTES:-7}
FT_CONFIG=${FT_CONFIG:-medium}  # FT_CONFIG=small with a tiny OVERRIDES and small CKPTs: a CPU smoke test
read -r -a OVERRIDE_ARGS <<< "${OVERRIDES:-}"
PY=${PY:-python}
UNO=${UNO:-uno}  # the installed command (a venv's bin/uno)
export PYTHONUNBUFFERED=1
start=$(date +%s)
if [ "${INSTALL:-1}" = 1 ]; then
  if [ -n "${WHEEL:-}" ]; then "$PY" -m pip install -q --no-deps --force-reinstall "$WHEEL"
  else UNO_WITH_CUDA=ON "$PY" -m pip install -q --no-build-isolation --no-deps .; fi
fi
for pair in uno=uno unbalanced=unbalanced fsr=free_space_rendering dr=depth_rendering; do
  method=${pair%%=*}; file=$CKPT/${pair#*=}.pt
  [ -f "$file" ] || { echo "missing $file: train it with docs/results/synthetic_medium/run.sh"; exit 2; }
  mkdir -p "$OUT/pretrain/$method"
  [ -f "$OUT/pretrain/$method/checkpoint.pt" ] || cp "$file" "$OUT/pretrain/$method/checkpoint.pt"
done
# Render the synthetic logs once before the processes start (they share the cache).
"$PY" -c 'import sys
from uno.loading.build import cached_dataset
from uno.loading.finetune_config import load_finetune_config
cfg = load_finetune_config(sys.argv[1], sys.argv[2:] + ["data.num_workers=16"])
print(len(cached_dataset(None, cfg.data, cfg.run.seed)), "labelled windows cached", flush=True)' "$FT_CONFIG" \
  "${OVERRIDE_ARGS[@]}"
# One job per fine-tuning run (method x budget) and per ablation run, JOBS at a time on the one GPU; a job
# started later gets the time left of MINUTES.
JOBS=${JOBS:-8}
begin=$(date +%s)
overrides=(--override data.num_workers=1)
for o in "${OVERRIDE_ARGS[@]}"; do overrides+=(--override "$o"); done
jobs_list=()
for method in uno uno_frozen implicito mp3; do
  for budget in 1 10 100 1000 all; do jobs_list+=("finetune $method --budgets $budget"); done
done
jobs_list+=("ablation unbalanced" "ablation fsr" "ablation dr")  # UnO's ablation run is uno_frozen at 100
failed=0
for job in "${jobs_list[@]}"; do
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || failed=1; done
  left=$(awk "BEGIN {print int($MINUTES * 60) - ($(date +%s) - $begin)}")  # MINUTES may be fractional
  [ "$left" -gt 60 ] || { echo "no time left for: $job (run again to go on)"; continue; }
  read -r -a words <<< "$job"
  log=$OUT/$(echo "$job" | tr ' ' '_' | tr -d -- '-').log
  "$UNO" bev-study "${words[@]}" --out "$OUT" --config "$FT_CONFIG" "${overrides[@]}" \
    --minutes "$(awk "BEGIN {print $left / 60}")" > "$log" 2>&1 &
done
while [ "$(jobs -rp | wc -l)" -gt 0 ]; do wait -n || failed=1; done
for log in "$OUT"/*.log; do echo "== $log"; tail -n 3 "$log"; done
"$UNO" bev-study report --out "$OUT"
echo "done in $(( $(date +%s) - start )) s on $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || echo cpu)"
exit $failed
