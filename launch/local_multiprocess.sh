#!/usr/bin/env bash
# Starts N JAX processes on this machine, wired together through jax.distributed (localhost), to
# exercise the multi-host code path on CPUs. Each process sees DEVICES fake CPU devices.
#
#   launch/local_multiprocess.sh 2 -- python -m wmdagger_jax.train --config push:tiny
#   NUM_DEVICES=2 PORT=12400 launch/local_multiprocess.sh 2 -- python my_script.py
#
# Logs: LOG_DIR (default /tmp/wmdagger_mp)/process_<i>.log. Exit code: 0 when every process exits 0,
# else the first failing process's (in process order), each failing process named on stderr.
set -euo pipefail
n=${1:?usage: local_multiprocess.sh N -- command ...}
shift
[ "${1:-}" = "--" ] && shift
[ "$#" -gt 0 ] || { echo "no command given" >&2; exit 2; }
port=${PORT:-$((12000 + RANDOM % 2000))}
devices=${NUM_DEVICES:-1}
log_dir=${LOG_DIR:-/tmp/wmdagger_mp}
mkdir -p "$log_dir"
pids=()
for ((i = 0; i < n; i++)); do
  WMDAGGER_COORDINATOR="localhost:$port" WMDAGGER_NUM_PROCESSES="$n" WMDAGGER_PROCESS_ID="$i" \
  JAX_PLATFORMS=cpu XLA_FLAGS="--xla_force_host_platform_device_count=$devices ${XLA_FLAGS:-}" \
    "$@" > "$log_dir/process_$i.log" 2>&1 &
  pids+=($!)
done
rc=0
for i in "${!pids[@]}"; do
  code=0
  wait "${pids[$i]}" || code=$?  # not `if ! wait`: $? would then be the negation's 0
  if [ "$code" -ne 0 ]; then
    echo "process $i (pid ${pids[$i]}) exited with $code (log: $log_dir/process_$i.log)" >&2
    [ "$rc" -eq 0 ] && rc=$code
  fi
done
exit "$rc"
