"""The base config: every key of the pipeline with the gpu-sized defaults: a re-export of the packaged `wmdagger_jax/configs/base.py`.

The configs ship inside the package, so that after `pip install` `--config base:tiny` finds them from
any directory; this file keeps `--config configs/base.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.base import get_config  # noqa: F401
