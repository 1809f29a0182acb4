"""Success vs number of synthesised samples (the paper's Table 2: 300/900/1500/3000, 20-shot pushing).

  python -m wmdagger_jax.sweep --sweep sweeps/push_samples:gpu --workdir runs/push_gpu

collect, tokenizer and world_model are shared with the base run (same fingerprint): only synthesis,
filter, policy and evaluation run per cell; the cell equal to the base run is linked whole.
"""

import ml_collections

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  variant = wm_config.parse_variant(arg)
  c = ml_collections.ConfigDict()
  c.base = "push"  # a packaged config (wmdagger_jax/configs/push.py) or a file path
  c.variant = variant
  c.axis = "samples"
  c.key = "synthesis.num_samples"
  c.points = (300, 900, 1500, 3000) if variant == "gpu" else (32, 64, 128)
  c.overrides = {"eval": {"methods": "wm_dagger"}}
  return c
