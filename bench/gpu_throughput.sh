#!/usr/bin/env bash
# Issue 19's figures on one GPU in one device call, each benchmark in its own process with its own
# timeout, every line appended to $OUT/bench.log as it is printed (a call stopped at its limit still
# returns what finished). Stops starting new benchmarks SECONDS after it began.
#   bash bench/gpu_throughput.sh SECONDS
# The world-model rows are the pipeline's gpu size (384 x 8, patch 2, 1152 tokens a clip, batch 64)
# under variants: XLA vs cuDNN attention, batch 128, depth 4 (per-layer vs fixed cost), width 768.
set -u
LIMIT=${1:-480}
OUT=${OUT:-/tmp/gpu_throughput_out}
mkdir -p "$OUT"
LOG="$OUT/bench.log"
deadline=$(( $(date +%s) + LIMIT ))
b() {  # b SECONDS ARGS...: one benchmark, skipped when the deadline is near
  local t=$1; shift
  local left=$(( deadline - $(date +%s) ))
  if (( left < 20 )); then echo "== skipped (${left}s left): $*" | tee -a "$LOG"; return; fi
  (( t > left )) && t=$left
  echo "== $(date -u +%H:%M:%S) python -m wmdagger_jax.bench $*" | tee -a "$LOG"
  local s=$(date +%s)
  timeout "$t" python -m wmdagger_jax.bench "$@" 2>&1 | grep --line-buffered -E '^(device|train|sample|\{)|Error' \
    | tee -a "$LOG"
  echo "   (${PIPESTATUS[0]}: $(( $(date +%s) - s )) s)" | tee -a "$LOG"
}
b 90 world_model --size gpu --skip-sample --steps 40
b 90 world_model --size gpu --skip-sample --steps 40 --attention-impl xla
b 60 dinov2 --batch 512 --dtype bfloat16 float32
b 150 policy --config push:gpu --batch 256 --episodes 256
b 120 sim --envs 4096 --steps 50
b 90 world_model --size gpu --skip-sample --steps 40 --attention-impl cudnn --set batch_size=128
b 90 world_model --size gpu --skip-sample --steps 40 --attention-impl cudnn --set depth=4
b 90 world_model --size gpu --steps 10 --attention-impl cudnn
b 90 world_model --size gpu --skip-sample --steps 40 --attention-impl cudnn --set hidden_size=768 --set num_heads=12
echo "done" | tee -a "$LOG"
