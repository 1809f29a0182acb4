"""Pick and place (the paper's Task 2): a re-export of the packaged `wmdagger_jax/configs/pick_place.py`.

The configs ship inside the package, so that after `pip install` `--config pick_place:tiny` finds them from
any directory; this file keeps `--config configs/pick_place.py:tiny` working in a clone. Edit the packaged
file, or copy it to start a config of your own.
"""

from wmdagger_jax.configs.pick_place import get_config  # noqa: F401
