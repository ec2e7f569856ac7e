#!/usr/bin/env bash
# Re-trains the reference weights shipped in the package (python/uno/checkpoints/uno_small.safetensors and
# its provenance uno_small.txt), which `uno demo` forecasts with: the `small` preset of the same code,
# trained on one GPU on 32 synthetic logs (the demo's CPU run has 8), batch 4. Run from the repository root
# with the package installed (CUDA build: UNO_WITH_CUDA=ON pip install --no-build-isolation .):
#   bash docs/reference/train.sh [RUN_DIR] [WEIGHTS]
# The defaults are the shipped weights' schedule (python/uno/checkpoints/uno_small.txt): STEPS 1500 (warm-up
# 2% of it, as the paper's), WORKERS 3 data processes. The weights go to RUN_DIR/uno_small.safetensors unless
# WEIGHTS names a file; REPLACE=1 writes them over the shipped file instead.
# LIMIT (seconds) stops the training early: the last checkpoint (every 250 steps) is exported all the same,
# and the provenance's `steps` says which step it is.
# COMMIT names the source commit where the tree is not a git checkout.
set -euo pipefail
RUN=${1:-runs/reference}
SHIPPED=python/uno/checkpoints/uno_small.safetensors
WEIGHTS=${2:-$([ "${REPLACE:-0}" = 1 ] && echo "$SHIPPED" || echo "$RUN/uno_small.safetensors")}
STEPS=${STEPS:-1500}
WORKERS=${WORKERS:-3}
PY=${PY:-python}
UNO=${UNO:-uno}  # the installed command (a venv's bin/uno)
ARGS=(--config small --out "$RUN" --resume data.batch_size=4 "data.num_workers=$WORKERS" data.options.logs=32
      "optim.total_steps=$STEPS" "optim.warmup_steps=$((STEPS / 50))" run.checkpoint_every=250 run.progress=false)
start=$(date +%s)
rc=0
timeout --signal=TERM "${LIMIT:-0}" "$UNO" train "${ARGS[@]}" || rc=$?
if [ "$rc" = 124 ]; then echo "training stopped at the ${LIMIT} s limit; exporting its last checkpoint"
elif [ "$rc" != 0 ]; then exit "$rc"; fi
wall=$(( $(date +%s) - start ))
# The mean training loss of the last 100 steps, from the run's TensorBoard scalars.
final_loss=$("$PY" - "$RUN/tb" <<'PY'
import sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
events = acc.Scalars("train/loss")
last = [e.value for e in events if e.step > events[-1].step - 100]
print(f"{sum(last) / len(last):.4f} (mean of the last {len(last)} logged steps up to step {events[-1].step})")
PY
)
card=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -n 1 || true)
"$UNO" weights --checkpoint "$RUN/checkpoint.pt" --out "$WEIGHTS" --bf16 \
  --note "command=bash docs/reference/train.sh (uno train ${ARGS[*]})" \
  --note "commit=${COMMIT:-$(git rev-parse HEAD 2>/dev/null || echo unknown)}" \
  --note "card=${card:-cpu}" --note "wall_time_s=$wall" --note "final_train_loss=$final_loss"
