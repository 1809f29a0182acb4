"""Folding (the paper's Task 4): grasp a cloth strip's edge and fold it over (6-DoF, rotation).

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config fold:tiny
  # one H100:
  python -m wmdagger_jax.train --config fold:gpu --workdir runs/fold_gpu

Any key can be overridden: --config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  c = wm_config.base_config()
  c.name = "fold"
  c.sim.task = "fold"
  c.eval.methods = wm_config.default_methods(c.sim.task)  # no dagger_oracle (the cloth expert has no expert_phase): config.DAGGER_TASKS
  c.sim.max_episode_steps = 150
  c = wm_config.get_variant(c, arg)
  if c.variant == "tiny":
    c.sim.max_episode_steps = 110
  return c
