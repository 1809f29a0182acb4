"""Soft-object pushing (the paper's Task 1): push a deformable bag into the target zone.

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config push:tiny
  # one H100 (the main comparison of RESULTS.md):
  python -m wmdagger_jax.train --config push:gpu --workdir runs/push_gpu

Any key can be overridden: --config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  c = wm_config.base_config()
  c.name = "push"
  c.sim.task = "push"
  return wm_config.get_variant(c, arg)
