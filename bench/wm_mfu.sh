#!/usr/bin/env bash
# What limits the world model's MFU on one GPU: the gpu-size train step under variants, one process
# each (same machine, so the ratios are comparable). Prints one "train:" JSON line per variant.
set -u
run() { echo "== $*"; timeout 150 python -m wmdagger_jax.bench world_model --size gpu128 --skip-sample --steps 20 "$@" \
          | grep -E "^(device|train):"; }
run                                          # default: implementation chosen by JAX
run --attention-impl xla
run --attention-impl cudnn
run --attention-impl cudnn --set batch_size=128
run --attention-impl cudnn --set hidden_size=768 --set num_heads=12
run --attention-impl cudnn --attention factorized
