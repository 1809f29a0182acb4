#!/usr/bin/env bash
# The push comparison on one GPU: the whole pipeline in WORKDIR, then its small artefacts (stage
# summaries, report, sample images, videos, metrics) copied to $OUT (the device tool's return folder).
#   bash bench/gpu_push.sh WORKDIR SECONDS [--config.key=value ...]
#   SWEEP=sweeps/push_demos:gpu bash bench/gpu_push.sh WORKDIR SECONDS --points 3 [--config.key=value ...]
# (the second runs cells of a sweep, `python -m wmdagger_jax.sweep`, in WORKDIR/sweeps/<axis>/<x>/; their
# small files come back the same way, to be assembled here with the sweep's --report-only)
# Stage times are in WORKDIR/<stage>/_stage.json ("seconds"); the run resumes if started again. Exits with
# the pipeline's status, so `gpu_push.sh ... && next` runs next only on a complete run.
set -u
W=$1; LIMIT=$2; shift 2
OUT=${OUT:-/tmp/gpu_push_out}
mkdir -p "$OUT"
# a resumed run (same machine) reuses the compiled programs of the earlier one
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-1}
python - <<'PY' | tee "$OUT/device.txt"
import jax; d = jax.devices()[0]
print("device:", d.platform, d.device_kind, "x", jax.device_count(), "jax", jax.__version__)
PY
# small artefacts back as one archive (the device tool returns files of at most 16 MB): summaries,
# reports, figures, the plan and the filter's similarities (for analysis here); no videos, datasets,
# checkpoints, parameters or shards. Written anew every 30 s while the pipeline runs (through a temporary
# name, so the archive in $OUT is always a whole one): a call the device tool stops before this script
# ends still returns the stages that finished.
snapshot() {
  mkdir -p "$W"
  (cd "$W" && find . -type f \( -name '*.json' -o -name '*.jsonl' -o -name '*.md' -o -name '*.png' \
     -o -name '*.txt' -o -name 'plan.npz' -o -name 'filter.npz' \) -size -8M \
     -not -path '*/checkpoints/*' -not -path '*/ckpt/*' -not -path '*/params/*' -not -path '*/shards/*' \
     -not -path '*/collect/demos/*' -not -path '*/collect/play/*' -not -path '*/d_virtual/*' | tar -czf "$OUT/.run.tgz.part" -T - ) \
    && mv -f "$OUT/.run.tgz.part" "$OUT/run.tgz"
}
( while sleep 30; do snapshot 2>/dev/null; done ) &
snapper=$!
start=$(date +%s)
if [ -n "${SWEEP:-}" ]; then entry=(-m wmdagger_jax.sweep --sweep "$SWEEP"); else entry=(-m wmdagger_jax.train --config push:gpu); fi
timeout "$LIMIT" python "${entry[@]}" --workdir "$W" "$@" \
  > >(tee "$OUT/train.log" | grep --line-buffered -v "it/s]$" | tail -c 20000) 2> "$OUT/train.err"
rc=$?
kill "$snapper" 2>/dev/null; wait "$snapper" 2>/dev/null
echo "rc=$rc wall=$(( $(date +%s) - start ))s" | tee -a "$OUT/train.log"
tail -c 6000 "$OUT/train.err"
snapshot
ls -la "$OUT/run.tgz"
# the persistent compilation cache this machine holds now (entries, size): what carrying it to a fresh
# machine of the same card would save is the stages' `compile` seconds
echo "compilation cache: $(ls "$JAX_COMPILATION_CACHE_DIR" 2>/dev/null | wc -l) entries, $(du -sh "$JAX_COMPILATION_CACHE_DIR" 2>/dev/null | cut -f1)"
for f in "$W"/*/_stage.json "$W"/sweeps/*/*/*/_stage.json; do [ -f "$f" ] || continue; python -c "
import json,sys; d=json.load(open('$f')); print('$f'.replace('$W/', '').rsplit('/', 1)[0], round(d.get('seconds',0),1), 'compile', json.dumps(d.get('compile',{})), json.dumps(d.get('summary',{}))[:600])"; done
exit $rc  # the pipeline's status (124: stopped at SECONDS; run again to resume)
