"""Sweep: success vs number of demos: a re-export of the packaged `wmdagger_jax/configs/sweeps/push_demos.py`.

The configs ship inside the package, so that after `pip install` `--sweep sweeps/push_demos:tiny` finds them from
any directory; this file keeps `--sweep configs/sweeps/push_demos.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.sweeps.push_demos import get_config  # noqa: F401
