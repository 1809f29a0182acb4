"""Folding (the paper's Task 4): grasp a cloth strip's edge and fold it over (6-DoF, rotation).

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config fold:tiny
  # one H100:
  python -m wmdagger_jax.train --config fold:gpu --workdir runs/fold_gpu

The task's own values (its episode length, ...) are the task's (sim/tasks/__init__.py) and the
methods default to every method the task supports. Any key can be overridden:
--config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  return wm_config.base_config("fold", wm_config.parse_variant(arg))
