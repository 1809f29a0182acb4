#!/usr/bin/env bash
# Issue 19's figures on one GPU in one device call, each benchmark in its own process with its own
# timeout, every line appended to $OUT/bench.log as it is printed (a call stopped at its limit still
# returns what finished). Stops starting new benchmarks SECONDS after it began.
#   bash bench/gpu_throughput.sh SECONDS [TAG ...]
# TAGs pick benchmarks and their order (default: all but policy_latency and wm_attn, in this order): wm, wm_xla,
# dinov2, policy, sim, wm_b128, wm_d4, wm_sample, wm_w768; dinov2 / dinov2_b2048 time cuDNN (auto) and XLA attention
# at batch 512 / 2048; policy_latency is policy without the evaluate
# harness; wm_attn times JAX's attention, models/layers.xla_attention and cuDNN's in turn in one process;
# sim_norender / sim_sub5 split the sim's step into physics and render (no render; half the substeps);
# sim_nopalm: the push scene without its palm's 9 contact pairs (tasks/push.drop_palm_contacts);
# sim_ls4: the solver's line-search cap 4 instead of the scene's 8 (not the same physics: BENCHMARKS.md 2026-12-25);
# synthesis times the plan, the world-model rollout, the filter's encoders and the simulator's replay at the gpu config;
# wm_profile / wm_profile_xla: where the train step's time goes (cuDNN / XLA attention; profiling.py).
# The world-model rows are the pipeline's gpu size (384 x 8, patch 2, 1152 tokens a clip, batch 64)
# under variants: JAX's default (XLA) vs layers.xla_attention vs cuDNN attention, batch 128, depth 4 (per-layer vs fixed cost), width 768.
set -u
LIMIT=${1:?usage: bash bench/gpu_throughput.sh SECONDS [TAG ...]}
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
  timeout "$t" python -m wmdagger_jax.bench "$@" 2>&1 | grep --line-buffered -E '^(device|train|sample|round|profile|\{)|Error' \
    | tee -a "$LOG"
  echo "   (${PIPESTATUS[0]}: $(( $(date +%s) - s )) s)" | tee -a "$LOG"
}
declare -A B=(
  [wm]="90 world_model --size gpu --skip-sample --steps 40"
  [wm_xla]="90 world_model --size gpu --skip-sample --steps 40 --attention-impl xla"
  [wm_profile]="150 world_model --size gpu --skip-sample --steps 20 --attention-impl cudnn --profile /tmp/wm_profile"
  [wm_profile_xla]="150 world_model --size gpu --skip-sample --steps 20 --attention-impl xla --profile /tmp/wm_profile_xla"
  [wm_attn]="240 world_model --size gpu --skip-sample --steps 40 --attention-impl jax,xla,cudnn --rounds 2"
  [dinov2]="90 dinov2 --batch 512 --dtype bfloat16 float32 --attention-impl auto,xla"
  [dinov2_b2048]="90 dinov2 --batch 2048 --dtype bfloat16 --attention-impl auto,xla"
  [policy]="150 policy --config push:gpu --batch 256 --episodes 256"
  [policy_latency]="60 policy --config push:gpu --batch 256"
  [sim]="120 sim --envs 4096 --steps 50"
  [sim_norender]="120 sim --envs 4096 --steps 50 --no-render"
  [sim_sub5]="120 sim --envs 4096 --steps 50 --substeps 5"
  [sim_nopalm]="120 sim --envs 4096 --steps 50 --no-palm-contacts"
  [sim_ls4]="120 sim --envs 4096 --steps 50 --ls-iterations 4"
  [synthesis]="200 synthesis --config push:gpu --num_clips 1500 --replay"
  [wm_b128]="90 world_model --size gpu --skip-sample --steps 40 --attention-impl cudnn --set batch_size=128"
  [wm_d4]="90 world_model --size gpu --skip-sample --steps 40 --attention-impl cudnn --set depth=4"
  [wm_sample]="90 world_model --size gpu --steps 10 --attention-impl cudnn"
  [wm_w768]="90 world_model --size gpu --skip-sample --steps 40 --attention-impl cudnn --set hidden_size=768 --set num_heads=12"
)
shift
tags=("$@")
(( ${#tags[@]} )) || tags=(wm wm_xla dinov2 policy sim wm_b128 wm_d4 wm_sample wm_w768)
for tag in "${tags[@]}"; do
  if [[ -z "${B[$tag]:-}" ]]; then echo "unknown benchmark tag $tag; expected one of ${!B[*]}" | tee -a "$LOG"; exit 2; fi
  # shellcheck disable=SC2086  # the entry's words on purpose
  b ${B[$tag]}
done
echo "done" | tee -a "$LOG"
