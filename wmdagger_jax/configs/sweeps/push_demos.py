"""Success vs number of expert demonstrations (the paper's Table 1: 1/3/5/10/20-shot pushing).

  python -m wmdagger_jax.sweep --sweep sweeps/push_demos:gpu --workdir runs/push_gpu
  python -m wmdagger_jax.sweep --sweep sweeps/push_demos:tiny --workdir runs/push_tiny

Each cell re-runs the whole pipeline (the k-shot world model sees only those k demos, as in the paper).
"""

import ml_collections

from wmdagger_jax import config as wm_config


def get_config(arg=None):
  variant = wm_config.parse_variant(arg)
  c = ml_collections.ConfigDict()
  c.base = "push"  # a packaged config (wmdagger_jax/configs/push.py) or a file path
  c.variant = variant
  c.axis = "demos"
  c.key = "data.num_demos"
  c.points = (1, 3, 5, 10, 20) if variant == "gpu" else (1, 3, 5)
  # w/o Filter beside the paper's WM-DAgger: on 5-shot push the paper's filter cost 16.8 of the 19.9
  # points the world model's clips gave (RESULTS.md, 2026-12-20); one more policy a cell (about 45 s on a GPU)
  c.overrides = {"eval": {"methods": "bc,dmd,wm_dagger,wm_dagger_no_filter" if variant == "gpu" else "bc,wm_dagger"}}
  return c
