#!/usr/bin/env bash
# Wheels for a GPU machine that has JAX with CUDA, flax, optax, orbax and OpenCV (a typical JAX
# container) but cannot reach a package registry: downloads here, for that machine's Python, the
# packages the pipeline needs beyond those, without their dependencies (the image has them).
#   bash launch/offline_wheels.sh DIR [PYTHON_VERSION] [EXTRA_PACKAGE ...]    # default 3.12
# then copy DIR there and install into a side directory (the image's own packages stay untouched):
#   pip install --no-index --no-deps --target /tmp/site DIR/*.whl && export PYTHONPATH=/tmp/site:$PWD
# The list is what the whole pipeline needs beyond such an image: mujoco and mujoco-mjx (with
# mujoco-mjx's imports glfw, pyopengl, trimesh), ml-collections, tensorboardX, google-crc32c, and
# tensorflow-datasets with array_record and the parts of tfds's own dependencies such images lack;
# versions are constraints.txt's; about 53 MB. Checked 2026-12-18: a venv holding only jax, flax,
# optax, orbax-checkpoint, opencv, numpy, pillow, scipy, absl-py, etils, protobuf, psutil, pyarrow,
# requests, six, tqdm, wrapt, matplotlib, safetensors, chex and pyyaml, plus these wheels installed as
# above, ran every stage of push:tiny. Videos (eval.num_videos > 0) also need imageio-ffmpeg (about
# 30 MB): name it as an extra package, or run with --config.eval.num_videos=0. promise is published
# as a source archive only: its (pure Python) wheel is built here.
set -euo pipefail
DIR=${1:?usage: bash launch/offline_wheels.sh DIR [PYTHON_VERSION] [EXTRA_PACKAGE ...]}
PY=${2:-3.12}
shift $(( $# >= 2 ? 2 : 1 ))
ROOT=$(cd "$(dirname "$0")/.." && pwd)
pkgs=(mujoco mujoco-mjx glfw pyopengl trimesh ml-collections tensorboardX google-crc32c
      tensorflow-datasets array_record dm-tree immutabledict simple-parsing docstring_parser termcolor toml
      tensorflow-metadata "$@")
plat=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64; do
  plat+=(--platform "$p")
done
mkdir -p "$DIR"
python3 -m pip download --no-deps --only-binary=:all: --python-version "$PY" --implementation cp \
  "${plat[@]}" -c "$ROOT/constraints.txt" -d "$DIR" "${pkgs[@]}"
python3 -m pip wheel --no-deps -c "$ROOT/constraints.txt" -w "$DIR" promise
ls -la "$DIR"
du -sh "$DIR"
