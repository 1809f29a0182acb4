#!/usr/bin/env bash
# Issue 15's levers on one GPU, one after another on a workdir that already holds a complete push run
# (bench/gpu_push.sh): each variant re-runs only the stages its config changes (run.overwrite=True),
# then its small outputs go to $OUT/levers.tgz at once, so a call stopped at its limit still returns
# what finished. A method's policy is reused only when none of the stages it reads changed
# (pipeline.method_fingerprint, Method.reads): BC and DAgger read only collect and are reused by every
# variant that leaves collect alone; any other method is retrained when an upstream stage changed, so
# list in each variant's eval.methods only the methods the variant changes.
#   bash bench/gpu_levers.sh WORKDIR SECONDS "TAG --config.a=1 ..." "TAG2 --config.b=2 ..." ...
# The variants share the common arguments in $LEVER_ARGS (e.g. the eval.methods, num_demos); $CONFIG
# (default push:gpu) names the base config.
set -u
W=$1; LIMIT=$2; shift 2
OUT=${OUT:-/tmp/gpu_levers_out}
mkdir -p "$OUT" /tmp/levers
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-1}
deadline=$(( $(date +%s) + LIMIT ))
for variant in "$@"; do
  read -r tag args <<< "$variant"
  left=$(( deadline - $(date +%s) ))
  if (( left < 30 )); then echo "[$tag] not run: ${left}s left" | tee -a /tmp/levers/levers.log; continue; fi
  start=$(date +%s)
  # shellcheck disable=SC2086  # the variant's arguments are words on purpose
  timeout "$left" python -m wmdagger_jax.train --config "${CONFIG:-push:gpu}" --workdir "$W" ${LEVER_ARGS:-} $args \
    --config.run.overwrite=True > "/tmp/levers/$tag.log" 2>&1
  rc=$?
  echo "[$tag] rc=$rc wall=$(( $(date +%s) - start ))s args: $args" | tee -a /tmp/levers/levers.log
  grep -v "it/s]$" "/tmp/levers/$tag.log" | grep "done in\|Error\|error\|success" | tail -n 20
  mkdir -p "/tmp/levers/$tag"
  for s in "$W"/*/; do
    s=$(basename "$s")
    [ -f "$W/$s/_stage.json" ] && cp "$W/$s/_stage.json" "/tmp/levers/$tag/${s}_stage.json"
  done
  cp "$W"/report/*.json "$W"/report/*.md "$W"/filter/filter.npz "$W"/filter/filter.json "$W"/policy/methods.json \
     "$W"/evaluate/results.json \
     "/tmp/levers/$tag/" 2>/dev/null
  tar -czf "$OUT/levers.tgz" -C /tmp levers
done
ls -la "$OUT/levers.tgz"
