"""Folding (the paper's Task 4): a re-export of the packaged `wmdagger_jax/configs/fold.py`.

The configs ship inside the package, so that after `pip install` `--config fold:tiny` finds them from
any directory; this file keeps `--config configs/fold.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.fold import get_config  # noqa: F401
