#!/usr/bin/env bash
# Table 2's BEV columns at CPU size (not the GPU results run): the four pre-training procedures
# (UnO, Unbalanced UnO, Free-Space-Rendering, Depth-Rendering) trained the same way on the CPU (small preset,
# STEPS steps of batch 4 on the 32 synthetic logs of the reference weights, seed 0), each fine-tuned with the
# encoder frozen on 100 labelled frames as run.sh's runs are (<= 600 steps, early stopping), evaluated on
# the same 18 held-out windows (every 10th). Two processes at a time, one thread each. From the repository root:
#   bash docs/results/bev_small_cpu/ablation.sh [OUT]      (OUT default runs/bev_small_ablation; resumable)
set -euo pipefail
OUT=${1:-runs/bev_small_ablation}
STEPS=${STEPS:-500}
PY=${PY:-python}
UNO=${UNO:-uno}  # the installed command (a venv's bin/uno)
export OMP_NUM_THREADS=1 PYTHONUNBUFFERED=1
PRE=(--pretrain-config small)
for o in data.batch_size=4 data.options.logs=32 "optim.total_steps=$STEPS" "optim.warmup_steps=$((STEPS / 50))" \
         data.num_workers=0 data.options.cache_dir=~/.cache/uno/synthetic run.checkpoint_every=250 run.progress=false; do
  PRE+=(--pretrain-override "$o")
done
FT=(--window-stride 10)
for o in optim.total_steps=600 optim.warmup_steps=20 run.checkpoint_every=50 bev.patience=4 data.num_workers=0 \
         data.options.cache_dir=~/.cache/uno/synthetic run.progress=false; do
  FT+=(--override "$o")
done
stage() { "$UNO" bev-study "$@" --out "$OUT" "${PRE[@]}" "${FT[@]}" > "$OUT/$1-$2.log" 2>&1; tail -n 1 "$OUT/$1-$2.log"; }
start=$(date +%s)
mkdir -p "$OUT"
stage pretrain uno & stage pretrain unbalanced & wait
stage pretrain fsr & stage pretrain dr & wait
stage ablation uno & stage ablation unbalanced & wait
stage ablation fsr & stage ablation dr & wait
"$UNO" bev-study report --out "$OUT" | tail -n 8
echo "done in $(( $(date +%s) - start )) s on $(nproc --all) CPU cores"
