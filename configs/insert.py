"""Insertion (the paper's Task 3): a re-export of the packaged `wmdagger_jax/configs/insert.py`.

The configs ship inside the package, so that after `pip install` `--config insert:tiny` finds them from
any directory; this file keeps `--config configs/insert.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.insert import get_config  # noqa: F401
