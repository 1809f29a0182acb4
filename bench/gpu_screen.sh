#!/usr/bin/env bash
# World-model variants on one GPU in one device call (issue 15's screen): bench/wm_screen.py on the gpu
# push config, its table and small artefacts (stage summaries, filter.json, figures) copied to $OUT.
#   bash bench/gpu_screen.sh WORKDIR SECONDS --set k=v,... --variant name:k=v,... [--variant ...]
# The table ($OUT/screen.json) is rewritten after each variant, so a cut call still returns the
# variants it finished; re-running the same command on the same machine resumes.
set -u
W=$1; LIMIT=$2; shift 2
OUT=${OUT:-/tmp/gpu_screen_out}
mkdir -p "$OUT"
export OUT PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-1}
python - <<'PY' | tee "$OUT/device.txt"
import jax; d = jax.devices()[0]
print("device:", d.platform, d.device_kind, "x", jax.device_count(), "jax", jax.__version__)
PY
start=$(date +%s)
timeout "$LIMIT" python bench/wm_screen.py --config configs/push.py:gpu --workdir "$W" --out "$W/screen.json" "$@" \
  > "$OUT/screen.log" 2>&1
echo "rc=$? wall=$(( $(date +%s) - start ))s" | tee -a "$OUT/screen.log"
grep -v "it/s\]$" "$OUT/screen.log" | tail -c 9000
(cd "$W" && find . -type f \( -name '_stage.json' -o -name 'filter.json' -o -name 'synthesis.json' \
   -o -name 'world_model.json' -o -name 'tokenizer.json' -o -name '*.png' -o -name 'metrics.jsonl' \) -size -4M \
   -not -path '*/checkpoints/*' -not -path '*/params/*' | tar -czf "$OUT/screen_files.tgz" -T -)
ls -la "$OUT"
