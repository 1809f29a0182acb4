"""Soft-object pushing (the paper's Task 1): a re-export of the packaged `wmdagger_jax/configs/push.py`.

The configs ship inside the package, so that after `pip install` `--config push:tiny` finds them from
any directory; this file keeps `--config configs/push.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.push import get_config  # noqa: F401
