"""Data layer: episodes (contract + validation), RLDS on disk (rlds), training windows and action
chunks (windows), host batching (loader); interop: RLDS TFRecord export and TFRecord conversion
(tfrecord), Open X-Embodiment import (openx), LeRobot import/export (lerobot), UMI import (umi, extra
`umi`). The README's "Data in and out" table lists each format with its test.

Submodules are imported explicitly (`from wmdagger_jax.data import rlds`); tensorflow_datasets,
pyarrow, zarr and imagecodecs are imported only inside the functions that need them.
"""

from wmdagger_jax.data.episodes import episode_length, normalize_quaternions, validate_episode

__all__ = ["episode_length", "normalize_quaternions", "validate_episode"]
