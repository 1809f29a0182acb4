"""The main comparison on each task of the sim (the paper's Tasks 1-4).

  python -m wmdagger_jax.sweep --sweep sweeps/tasks:gpu --workdir runs/tasks_gpu
"""

import ml_collections

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  variant = wm_config.parse_variant(arg)
  c = ml_collections.ConfigDict()
  c.base = "push"  # a packaged config (wmdagger_jax/configs/push.py) or a file path
  c.variant = variant
  c.axis = "task"
  c.key = "sim.task"
  c.points = ("push", "pick_place", "insert", "fold")
  c.overrides = {"eval": {"methods": "bc,dmd,wm_dagger" if variant == "gpu" else "bc,wm_dagger"}}
  return c
