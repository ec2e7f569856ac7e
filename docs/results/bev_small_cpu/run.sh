#!/usr/bin/env bash
# A CPU-sized BEV run (not the GPU results run): the shipped `uno_small` reference weights (small
# preset, trained on an H200: python/uno/checkpoints/uno_small.txt) fine-tuned (all weights, and "frozen":
# encoder frozen) on BUDGETS labelled frames of the small preset's synthetic logs, beside ImplicitO and MP3
# trained from scratch on the same labels, every run capped at STEPS steps with early stopping (validation
# every 50 steps, patience 4), then `uno eval-bev` (the small grid: 0.4 m over 32 m x 32 m, t = 0, 0.5, ...,
# 3 s) and the report (Fig. 3 shape). JOBS runs at a time (default 2), one thread each. Run from the
# repository root with uno installed:
#   bash docs/results/bev_small_cpu/run.sh [OUT]        (OUT default runs/bev_small_cpu; resumable)
set -euo pipefail
OUT=${1:-runs/bev_small_cpu}
STEPS=${STEPS:-600}
BUDGETS=${BUDGETS:-1 10 100 1000 all}
JOBS=${JOBS:-2}
PY=${PY:-python}
UNO=${UNO:-uno}  # the installed command (a venv's bin/uno)
export OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
COMMON=(--config small --resume "optim.total_steps=$STEPS" optim.warmup_steps=20 run.checkpoint_every=50
        bev.patience=4 data.num_workers=0 data.options.cache_dir=~/.cache/uno/synthetic run.progress=false)
one() {  # $1 method folder, $2 budget, then uno finetune options
  local run=$OUT/runs/$1/$2; shift 2
  if ls "$run"/bev_eval_*.json > /dev/null 2>&1; then return 0; fi
  "$UNO" finetune --labels "${run##*/}" --out "$run" "$@" "${COMMON[@]}" > "$run.log" 2>&1
  "$UNO" eval-bev --checkpoint "$run/checkpoint.pt" >> "$run.log" 2>&1
  tail -n 2 "$run.log"
}
start=$(date +%s)
mkdir -p "$OUT/runs/uno" "$OUT/runs/uno_frozen" "$OUT/runs/implicito" "$OUT/runs/mp3"
for b in $BUDGETS; do
  for job in "uno --checkpoint uno_small" "uno_frozen --checkpoint uno_small --frozen" "implicito --head implicito" \
             "mp3 --head mp3"; do
    read -r -a args <<< "$job"
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
    one "${args[0]}" "$b" "${args[@]:1}" &
  done
done
wait
"$UNO" bev-study report --out "$OUT"
echo "done in $(( $(date +%s) - start )) s on $(nproc --all) CPU cores"
