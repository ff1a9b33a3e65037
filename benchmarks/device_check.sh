#!/usr/bin/env bash
# One prepared check of the accelerator paths: at most 8 minutes on one GPU, one table at the end.
#
#   benchmarks/device_check.sh [OUT_DIR]                      # on the machine's accelerator
#   JAX_PLATFORMS=cpu benchmarks/device_check.sh [OUT_DIR]    # on the CPU, smaller sizes
#   DEVICE_CHECK_DRY_RUN=1 benchmarks/device_check.sh         # print the steps, run nothing
#   DEVICE_CHECK_STEPS=tests,pseudo ...                       # only these steps
#   DEVICE_CHECK_TESTS="tests/x.py ..." ...                   # another test subset
#
# Steps, each in its own processes under its own time limit (a step that fails or runs out of
# time is reported as such and the next one runs):
#   tests    the fast test subset: GCC, pseudo-labels, models, losses, train steps (not slow)
#   gcc      python -m benchmarks.gcc throughput, N = 128 .. 4096 (CPU: 128, 256), 10 iterations
#   train    python -m benchmarks.train throughput, train step at 4,096 points, 8 tuples (CPU: 1,024)
#   pseudo   python -m benchmarks.pseudo_labels scale, demo model, 40,000 clouds, K = 50 (CPU: 2,000)
#   stages   the demo's stages on the smoke worlds at the real configs' sizes for a few steps
#            (benchmarks/device_check_config.py; CPU: its 1,024-point variant)
# Peak device memory per step: every Python process of the step appends its peak to a file
# (benchmarks/device_check_hook/sitecustomize.py, put on PYTHONPATH here); on the CPU that is
# the processes' peak resident memory. Logs and the table go to OUT_DIR (default
# /tmp/device_check). Run from the repository root; PYTHON overrides the interpreter.
set -uo pipefail

cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
OUT=${1:-/tmp/device_check}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
export PYTHONPATH="$PWD/benchmarks/device_check_hook${PYTHONPATH:+:$PYTHONPATH}"

if [[ "${JAX_PLATFORMS:-}" == cpu ]]; then
  MODE=cpu
  GCC_SIZES=128,256; TRAIN_POINTS=1024; TRAIN_STEPS=2; CLOUDS=2000; STAGES_CFG=benchmarks/device_check_config.py:cpu
  LIMITS=(tests:900 gcc:300 train:300 pseudo:600 stages:600)
else
  MODE=device
  GCC_SIZES=128,256,512,1024,4096; TRAIN_POINTS=4096; TRAIN_STEPS=3; CLOUDS=40000
  STAGES_CFG=benchmarks/device_check_config.py
  LIMITS=(tests:90 gcc:75 train:60 pseudo:135 stages:120)  # 480 s in all
fi
if [[ $MODE == cpu ]]; then  # the CPU runs the whole suite elsewhere (make test): a few files here
  TESTS=${DEVICE_CHECK_TESTS:-tests/test_pseudo_labels.py tests/test_pseudo_label_scale.py}
else
  TESTS=${DEVICE_CHECK_TESTS:-tests/gcc/test_gcc_fast_path.py tests/gcc/test_gcc_batched.py tests/gcc/test_gcc_core.py \
tests/test_pseudo_labels.py tests/test_pseudo_label_scale.py tests/test_losses.py}
fi

declare -A CMD
CMD[tests]="$PY -m pytest -q -m 'not slow' -p no:cacheprovider $TESTS"
CMD[gcc]="$PY -m benchmarks.gcc throughput --sizes $GCC_SIZES --iters 10 --tables main --torch-max-n 0"
CMD[train]="$PY -m benchmarks.train throughput --points $TRAIN_POINTS --tuples 8 --steps $TRAIN_STEPS --no-reference"
CMD[pseudo]="$PY -m benchmarks.pseudo_labels scale --clouds $CLOUDS --k 50 --models demo"
CMD[stages]="rm -rf '$OUT/stages_workdir' && $PY -m experiments.run --config=$STAGES_CFG --workdir='$OUT/stages_workdir'"

# The tests pin JAX to the CPU unless told otherwise (tests/conftest.py): on an accelerator,
# name its platform so that they run there.
if [[ $MODE == device ]]; then
  PLATFORM=$($PY -c "import jax; print(jax.devices()[0].platform)" 2>/dev/null || echo unknown)
  [[ $PLATFORM == gpu ]] && PLATFORM=cuda
  CMD[tests]="JAX_PLATFORMS=$PLATFORM ${CMD[tests]}"
fi

echo "device_check: mode $MODE, output in $OUT"
: > "$OUT/steps.tsv"
WANT=",${DEVICE_CHECK_STEPS:-tests,gcc,train,pseudo,stages},"
for entry in "${LIMITS[@]}"; do
  step=${entry%%:*}; limit=${entry##*:}
  [[ $WANT == *",$step,"* ]] || continue
  echo "== $step (limit ${limit} s): ${CMD[$step]}"
  if [[ -n "${DEVICE_CHECK_DRY_RUN:-}" ]]; then
    continue
  fi
  : > "$OUT/$step.peaks"
  start=$(date +%s.%N)
  DEVICE_CHECK_PEAKS="$OUT/$step.peaks" timeout --signal=TERM --kill-after=10 "$limit" \
    bash -c "${CMD[$step]}" > "$OUT/$step.log" 2>&1
  rc=$?
  printf '%s\t%s\t%s\t%s\t%s\n' "$step" "$rc" "$start" "$(date +%s.%N)" "$limit" >> "$OUT/steps.tsv"
  tail -n 3 "$OUT/$step.log"
done
[[ -n "${DEVICE_CHECK_DRY_RUN:-}" ]] && exit 0

$PY -m benchmarks.device_check_table "$OUT" "$MODE" | tee "$OUT/table.md"
