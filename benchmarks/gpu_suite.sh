#!/usr/bin/env bash
# Every accelerator benchmark in one go, cut off at 9 min 20 s in all (the limits below; not yet run on a GPU): VGGT-1B backbone and the full UniPR-3D
# descriptor at 392x518, single frame and 5-frame sequences, float32 and bfloat16, XLA and cuDNN attention; the
# seq5 train step in bfloat16; exact search; the inference engine on every device, with the frame cache; each
# program's measured time beside the planner's roofline estimate of it. Writes benchmarks/results/*.json (or $BENCHMARK_RESULTS/), and copies
# them to $OUT when set.
#
#   bash benchmarks/gpu_suite.sh            # with the project installed in the current Python
#   PYTHON=.venv/bin/python bash benchmarks/gpu_suite.sh
#
# Without a GPU it runs the same scripts at tiny sizes on CPU, which checks the wiring in about two minutes.
# A failing or overlong benchmark is reported and the suite goes on; the exit status counts the failures.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
backend=$($PYTHON -c 'import jax; print(jax.default_backend())') || exit 1
failures=0

run() {  # run LIMIT_SECONDS SCRIPT ARGS...: one benchmark, its own process, cut off at the limit
  local limit=$1
  shift
  echo "=== $* (limit ${limit}s)"
  if ! timeout "$limit" "$PYTHON" "$@"; then
    echo "!!! failed or timed out: $*"
    failures=$((failures + 1))
  fi
}

if [ "$backend" = "gpu" ]; then
  full=(--preset vggt_1b --image-size 392x518)
  for dtype in float32 bfloat16; do
    run 50 benchmarks/backbone.py "${full[@]}" --frames 5 --dtype "$dtype" --attention xla --repeats 10
  done
  run 50 benchmarks/backbone.py "${full[@]}" --frames 5 --dtype bfloat16 --attention cudnn --repeats 10
  run 50 benchmarks/descriptor.py "${full[@]}" --frames 5 --batch-size 1 --dtype bfloat16 --attention cudnn --repeats 10
  run 50 benchmarks/descriptor.py "${full[@]}" --frames 1 --batch-size 8 --dtype bfloat16 --attention cudnn --repeats 10
  run 40 benchmarks/descriptor.py "${full[@]}" --frames 5 --batch-size 1 --dtype float32 --attention xla --repeats 5
  run 120 benchmarks/train_step.py --preset vggt_1b --image-size 392x518 --frames 5 --queries 1 --negatives 8 \
    --dtypes bfloat16 --remat full --scan --repeats 3
  run 40 benchmarks/search.py --database-rows 100000 1000000 --dtype float16
  devices=$($PYTHON -c 'import jax; print(jax.device_count())')
  run 90 benchmarks/inference.py "${full[@]}" --devices "$devices" --images 32 --frames 20
else
  echo "no GPU (backend: $backend): checking the suite at tiny sizes on CPU (results in a temporary folder)"
  export BENCHMARK_RESULTS=${BENCHMARK_RESULTS:-$(mktemp -d)}
  tiny=(--preset tiny --image-size 56x70)
  run 120 benchmarks/backbone.py "${tiny[@]}" --frames 5 --dtype bfloat16 --attention xla --repeats 2
  run 120 benchmarks/descriptor.py "${tiny[@]}" --frames 5 --batch-size 1 --dtype float32 --repeats 2
  run 180 benchmarks/train_step.py "${tiny[@]}" --frames 3 --queries 1 --negatives 2 --dtypes bfloat16 \
    --remat full --small-heads --repeats 2
  run 120 benchmarks/search.py --database-rows 10000 --dtype float16
  run 120 benchmarks/inference.py --preset tiny --image-size 112x140 --images 16 --frames 10  # 80 patches a frame: more than the 64 clusters
fi

# Each program's measured time beside the planner's roofline estimate of it (on a device targets.json lists)
run 20 benchmarks/roofline_calibration.py

if [ -n "${OUT:-}" ]; then
  mkdir -p "$OUT/results" && cp "${BENCHMARK_RESULTS:-benchmarks/results}"/*.json "$OUT/results/"
fi
echo "gpu_suite: $failures failure(s)"
exit "$failures"
