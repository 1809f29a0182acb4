"""Insertion (the paper's Task 3): grasp a thin plate and insert it into a narrow slot.

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config insert:tiny
  # one H100:
  python -m wmdagger_jax.train --config insert:gpu --workdir runs/insert_gpu

Any key can be overridden: --config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  c = wm_config.base_config()
  c.name = "insert"
  c.sim.task = "insert"
  c.eval.methods = wm_config.default_methods(c.sim.task)  # every method: config.DAGGER_TASKS
  c.sim.max_episode_steps = 150
  c = wm_config.get_variant(c, arg)
  if c.variant == "tiny":
    c.sim.max_episode_steps = 130
  return c
