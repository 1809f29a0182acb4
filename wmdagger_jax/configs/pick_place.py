"""Pick and place (the paper's Task 2): grasp one of 3 seen object variants and drop it into a bin.
(Evaluate on the 2 unseen variants, trained on the seen ones as in the paper, with
--config.eval.objects=unseen; --config.sim.objects=unseen would collect the demos and play with them.)

  # two CPU cores, minutes:
  python -m wmdagger_jax.train --config pick_place:tiny
  # one H100:
  python -m wmdagger_jax.train --config pick_place:gpu --workdir runs/pick_place_gpu

The task's own values (its episode length, ...) are the task's (sim/tasks/__init__.py) and the
methods default to every method the task supports. Any key can be overridden:
--config.data.num_demos=5 --config.run.stages=collect,tokenizer
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  return wm_config.base_config("pick_place", wm_config.parse_variant(arg))
