#!/usr/bin/env bash
# One run on a GPU machine: build the package with CUDA, run the test suite (CPU and CUDA tests),
# compute-sanitizer (memcheck, racecheck) over the CUDA tests, every benchmark, and the paper-preset
# training step. Results go to $OUT (default bench/out): results.md (tables), tests.txt,
# sanitizer.txt, build.txt.
#   usage: bash bench/gpu_suite.sh [--quick]   (--quick: tests + benchmarks at 1/4 scale, no sanitizer)
set -uo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
OUT=${OUT:-$REPO/bench/out}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
QUICK=${1:-}
SCALE=1.0; [ "$QUICK" = "--quick" ] && SCALE=0.25
RES="$OUT/results.md"

{
  echo "# GPU suite, $(date -u +%Y-%m-%d)"
  echo
  echo '```'
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
  python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"
  echo '```'
} > "$RES"

echo "== build" | tee "$OUT/build.txt"
( cd "$REPO" && UNO_WITH_CUDA=ON python -m pip install -v --no-build-isolation --no-deps . ) \
  >> "$OUT/build.txt" 2>&1 || { echo "build failed"; tail -50 "$OUT/build.txt"; exit 1; }
tail -3 "$OUT/build.txt"
cd /tmp  # import the installed package, not the source tree
python -c "import uno_ext, json; print(json.dumps(uno_ext.build_info(), indent=1))" | tee -a "$RES"

echo "== tests"
timeout 900 python -m pytest -q -p no:cacheprovider -rs "$REPO/tests" 2>&1 | tee "$OUT/tests.txt" | tail -30

if [ "$QUICK" != "--quick" ] && command -v compute-sanitizer >/dev/null; then
  echo "== compute-sanitizer" | tee "$OUT/sanitizer.txt"
  for tool in memcheck racecheck; do
    echo "-- $tool" | tee -a "$OUT/sanitizer.txt"
    timeout 600 compute-sanitizer --tool "$tool" --error-exitcode 99 \
      python -m pytest -q -p no:cacheprovider -x -k "cuda and not large and not compile" \
      "$REPO/tests" >> "$OUT/sanitizer.txt" 2>&1
    echo "$tool exit code $?" | tee -a "$OUT/sanitizer.txt"
    grep -E "ERROR SUMMARY|RACECHECK SUMMARY" "$OUT/sanitizer.txt" | tail -2
  done
fi

echo "== benchmarks"
for b in "$REPO"/bench/bench_*.py; do
  echo "" >> "$RES"; echo "## $(basename "$b")" >> "$RES"
  timeout 300 python "$b" --device cuda --scale "$SCALE" --markdown 2>&1 | tee -a "$RES"
done
if [ -f "$REPO/bench/gpu_train_step.py" ]; then
  echo "" >> "$RES"; echo "## gpu_train_step.py" >> "$RES"
  timeout 300 python "$REPO/bench/gpu_train_step.py" 2>&1 | tee -a "$RES"
fi
