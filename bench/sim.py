"""Throughput of the MJX envs with the eye-in-hand JAX renderer: env-steps/s for N envs
(`python -m wmdagger_jax.bench sim` is the same measurement; this script is kept for the commands in
BENCHMARKS.md).

  python bench/sim.py --task push --envs 1024 4096 --image 64 --steps 50
  python bench/sim.py --task push --envs 64 --steps 20 --no-render      # physics only

One jitted program per (envs, render): reset, then a `lax.scan` of `--steps` control steps (each
`sim.substeps` physics substeps + one rendered frame; sim/rollout.py's closed loop) driven by the
task's scripted expert; timed after one warm-up call. Prints one JSON line per setting. Needs only
jax + mujoco/mjx (no tfds, no ml_collections). On CPU keep --envs <= 256 (docs/simulation.md: larger batches deadlocked on jax 0.10.2).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from wmdagger_jax import parallel  # noqa: E402  (after the path: the clone's package)

parallel.configure_xla()  # this entry point's one side effect, before JAX starts

import jax  # noqa: E402

from wmdagger_jax import bench as wm_bench  # noqa: E402  (the implementation: `python -m wmdagger_jax.bench sim`)


def bench(task: str, num_envs: int, steps: int, image: int, render: bool, substeps: int,
          palm_contacts: bool = True, ls_iterations: int | None = None) -> dict:
  return {**wm_bench.bench_sim(task, num_envs, steps, image, render, substeps, palm_contacts, ls_iterations),
          "device": str(jax.devices()[0])}


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  wm_bench.add_sim_arguments(p)
  a = p.parse_args(argv)
  for n in a.envs:
    print(json.dumps(bench(a.task, n, a.steps, a.image, not a.no_render, a.substeps, not a.no_palm_contacts,
                           a.ls_iterations)), flush=True)


if __name__ == "__main__":
  main()
