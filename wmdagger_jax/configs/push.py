"""Soft-object pushing (the paper's Task 1): push a deformable bag into the target zone.

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config push:tiny
  # one H100 (the main comparison of RESULTS.md):
  python -m wmdagger_jax.train --config push:gpu --workdir runs/push_gpu

The task's own values (its episode length, ...) are the task's (sim/tasks/__init__.py) and the
methods default to every method the task supports. Any key can be overridden:
--config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  return wm_config.base_config("push", wm_config.parse_variant(arg))
