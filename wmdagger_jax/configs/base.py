"""Base config: every key of the pipeline with gpu-sized defaults (see wmdagger_jax/config.py).

Task files (push.py, ... beside this one) start from this. Run it directly only to inspect the defaults:

  python -m wmdagger_jax.train --config base:tiny --config.run.stages=collect
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  return wm_config.get_variant(wm_config.base_config(), arg)
