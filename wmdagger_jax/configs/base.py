"""Base config: every key of the pipeline with its defaults (wmdagger_jax/config/keys.py), for the
default task (push). Task files (push.py, ... beside this one) are the same with their task. Run it
directly only to inspect the defaults:

  python -m wmdagger_jax.train --config base:tiny --config.run.stages=collect
"""

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  return wm_config.base_config(variant=wm_config.parse_variant(arg))
