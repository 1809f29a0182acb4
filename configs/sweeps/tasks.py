"""Sweep: the main comparison on each task: a re-export of the packaged `wmdagger_jax/configs/sweeps/tasks.py`.

The configs ship inside the package, so that after `pip install` `--sweep sweeps/tasks:tiny` finds them from
any directory; this file keeps `--sweep configs/sweeps/tasks.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.sweeps.tasks import get_config  # noqa: F401
