#!/usr/bin/env bash
# The GPU results run of the point cloud study: the medium preset (python/uno/configs/medium.yaml: the paper's region, F,
# layer counts, decoder and renderer at a 0.3125 m voxel) on one GPU, one stage per device call (a call's
# machine is bare: every stage installs the package and ends with whole files in OUT). Run from the
# repository root:  bash docs/results/synthetic_medium/run.sh STAGE [OUT]      (OUT default runs/synthetic_medium)
# Stages, in order:
#   AB  UnO and Unbalanced UnO trained side by side (uno train --config medium) -> OUT/ckpt/uno.pt, unbalanced.pt
#   CD  Free-Space-Rendering and Depth-Rendering (uno train loss.mode=free_space_rendering | depth_rendering),
#       same data and schedule, and beside them the 4D-Occ-style baseline (configs/4docc_medium.yaml,
#       OCC4D_CONFIG names another) -> OUT/ckpt/free_space_rendering.pt, depth_rendering.pt, 4docc.pt
#   R   geometric 4D occupancy (uno eval-recall: recall at precision 0.7 per class) of the four world models
#       and 4D-Occ where OUT/ckpt/4docc.pt exists -> OUT/recall/recall.{md,json}, recall_per_class.png;
#       RECALL_ARGS adds uno eval-recall options
#   E   the renderers (early stopping) and every method on the whole held-out split, both protocols,
#       breakdowns and paired bootstrap -> OUT/eval/results.{md,json}
# OUT/ckpt/*.pt are evaluation checkpoints (`uno weights --out X.pt --bf16`: bf16 weights and the config, no
# optimizer; 15.6 MB each), which `uno eval` reads: the tables can be re-scored from them anywhere.
# Every stage first installs the package (CUDA build, or WHEEL=path a wheel built before) and renders the
# synthetic logs once into the config's cache_dir. A training is stopped after LIMIT seconds (default 330);
# its last checkpoint (every 250 steps) is exported all the same, and stages.txt records the step reached;
# the same stage run again on the same OUT goes on from there (uno train --resume). A model whose OUT/ckpt/X.pt
# already exists (carried in from an earlier call) is not trained again; E and R score the models whose
# checkpoints exist and name the missing ones.
# EXTRA adds config overrides to every stage (the same for all four world models); EVAL_ARGS adds uno eval
# options to E (quick options are named in the tables' header); CONFIG (default medium) names the config
# (CONFIG=small with a tiny EXTRA is a CPU smoke test of this script); INSTALL=0 skips the install.
set -euo pipefail
STAGE=${1:?usage: run.sh AB|CD|E|R [OUT]}
OUT=${2:-runs/synthetic_medium}
LIMIT=${LIMIT:-330}
PY=${PY:-python}
UNO=${UNO:-uno}  # the installed command (a venv's bin/uno)
CONFIG=${CONFIG:-medium}
read -r -a EXTRA_ARGS <<< "${EXTRA:-}"
read -r -a EVAL_OPTIONS <<< "${EVAL_ARGS:-}"
export PYTHONUNBUFFERED=1
CKPT=$OUT/ckpt
mkdir -p "$CKPT"
UNO=("$UNO")
start=$(date +%s)

if [ "${INSTALL:-1}" = 1 ]; then
  if [ -n "${WHEEL:-}" ]; then "$PY" -m pip install -q --no-deps --force-reinstall "$WHEEL"
  else UNO_WITH_CUDA=ON "$PY" -m pip install -q --no-build-isolation --no-deps .; fi
fi
# shellcheck disable=SC2016
"$PY" -c 'import sys
from uno.jobs.common import HELD_OUT_SEED_OFFSET
from uno.loading.config import load_config
from uno.loading.build import build_dataset
cfg = load_config(sys.argv[1], sys.argv[2:] + ["data.num_workers=16"])
for seed in (cfg.run.seed, cfg.run.seed + HELD_OUT_SEED_OFFSET):
    print(f"seed {seed}: {len(build_dataset(cfg.data, seed))} windows cached", flush=True)' "$CONFIG" "${EXTRA_ARGS[@]}"

together() {  # commands at once; fails if one fails, except for a stop at the time limit (124)
  local pids=() i=0 rc
  for cmd in "$@"; do i=$((i + 1)); "$cmd" > "$OUT/$STAGE-$i.log" 2>&1 & pids+=($!); done
  set +e; local codes=(); for pid in "${pids[@]}"; do wait "$pid"; codes+=($?); done; set -e
  for i in $(seq 1 $#); do tail -n 3 "$OUT/$STAGE-$i.log"; done
  for rc in "${codes[@]}"; do
    if [ "$rc" = 124 ]; then echo "a training of stage $STAGE stopped at the ${LIMIT} s limit"
    elif [ "$rc" != 0 ]; then return "$rc"; fi
  done
}
exported() {  # $1 checkpoint name: its evaluation checkpoint exists (carried in), so its training is skipped
  if [ -f "$CKPT/$1.pt" ]; then echo "$CKPT/$1.pt exists: not trained again (remove it to retrain)"; return 0; fi
  return 1
}
train() {  # $1: run folder name, then overrides
  local name=$1; shift
  exported "$name" && return 0
  timeout --signal=TERM "$LIMIT" "${UNO[@]}" train --config "$CONFIG" --out "$OUT/$name" --resume run.progress=false \
    "$@" "${EXTRA_ARGS[@]}"
}
uno_model() { train uno; }
unbalanced() { train unbalanced loss.mode=unbalanced; }
occ4d() {
  exported 4docc && return 0
  timeout --signal=TERM "$LIMIT" "${UNO[@]}" train --config "${OCC4D_CONFIG:-4docc_medium}" --out "$OUT/4docc" --resume \
    run.progress=false "${EXTRA_ARGS[@]}"
}
free_space() { train free_space_rendering loss.mode=free_space_rendering; }
depth_rendering() { train depth_rendering loss.mode=depth_rendering; }
export_ckpt() {  # $1 source checkpoint, $2 name; uno weights' line (size, step) goes into stages.txt
  if [ ! -f "$1" ] && [ -f "$CKPT/$2.pt" ]; then return 0; fi  # carried in, not trained here
  if [ ! -f "$1" ]; then  # a training stopped at LIMIT before its first checkpoint: say so, export the others
    echo "no checkpoint $1 yet (stopped before its first checkpoint): run stage $STAGE again" | tee -a "$OUT/stages.txt"
    return 0
  fi
  "${UNO[@]}" weights --checkpoint "$1" --out "$CKPT/$2.pt" --bf16 | tee -a "$OUT/stages.txt"
}
have() {  # $1 checkpoint name, $2 its method: OUT/ckpt/$1.pt exists; else the stage says it leaves $2 out
  [ -f "$CKPT/$1.pt" ] && return 0
  echo "stage $STAGE: $CKPT/$1.pt missing, $2 left out"
  return 1
}

case "$STAGE" in
  AB)
    together uno_model unbalanced
    export_ckpt "$OUT/uno/checkpoint.pt" uno
    export_ckpt "$OUT/unbalanced/checkpoint.pt" unbalanced ;;
  CD)
    together free_space depth_rendering occ4d
    export_ckpt "$OUT/free_space_rendering/checkpoint.pt" free_space_rendering
    export_ckpt "$OUT/depth_rendering/checkpoint.pt" depth_rendering
    export_ckpt "$OUT/4docc/checkpoint.pt" 4docc ;;
  R)  # every world model whose checkpoint exists (the missing ones are named)
    models=()
    for pair in "UnO=uno" "Unbalanced UnO=unbalanced" "Free-Space-Rendering=free_space_rendering" \
                "Depth-Rendering=depth_rendering" "4D-Occ=4docc"; do
      label=${pair%%=*}; name=${pair#*=}
      have "$name" "$label" && models+=(--checkpoint "$label=$CKPT/$name.pt")
    done
    "${UNO[@]}" eval-recall "${models[@]}" --out "$OUT/recall" ${RECALL_ARGS:-} 2>&1 | tee -a "$OUT/R.log" ;;
  E)  # UnO and every baseline whose checkpoint exists (the missing ones are named in the tables)
    mkdir -p "$OUT/eval"
    baselines=()
    have unbalanced "Unbalanced UnO" && baselines+=(--unbalanced "$CKPT/unbalanced.pt")
    have free_space_rendering Free-Space-Rendering && baselines+=(--free-space "$CKPT/free_space_rendering.pt")
    have depth_rendering Depth-Rendering && baselines+=(--depth-rendering "$CKPT/depth_rendering.pt")
    "${UNO[@]}" eval --checkpoint "$CKPT/uno.pt" --out "$OUT/eval" "${baselines[@]}" \
      "${EVAL_OPTIONS[@]}" run.progress=false "${EXTRA_ARGS[@]}" 2>&1 | tee -a "$OUT/E.log" ;;
  *)
    echo "unknown stage $STAGE (AB, CD, E, R)"; exit 2 ;;
esac
echo "stage $STAGE done in $(( $(date +%s) - start )) s on $(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null || echo cpu)" \
  | tee -a "$OUT/stages.txt"
