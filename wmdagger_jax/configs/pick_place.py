"""Pick and place (the paper's Task 2): grasp one of 3 seen object variants and drop it into a bin.
(Evaluate on the 2 unseen variants with --config.sim.objects=unseen.)

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config pick_place:tiny
  # one H100:
  python -m wmdagger_jax.train --config pick_place:gpu --workdir runs/pick_place_gpu

Any key can be overridden: --config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  c = wm_config.base_config()
  c.name = "pick_place"
  c.sim.task = "pick_place"
  c.eval.methods = wm_config.default_methods(c.sim.task)  # every method: config.DAGGER_TASKS
  c.sim.max_episode_steps = 150
  c = wm_config.get_variant(c, arg)
  if c.variant == "tiny":
    c.sim.max_episode_steps = 110
  return c
