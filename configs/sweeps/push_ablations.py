"""The ablation table's methods in one run (a run config): a re-export of the packaged `wmdagger_jax/configs/sweeps/push_ablations.py`.

The configs ship inside the package, so that after `pip install` `--config sweeps/push_ablations:tiny` finds them from
any directory; this file keeps `--config configs/sweeps/push_ablations.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.sweeps.push_ablations import get_config  # noqa: F401
