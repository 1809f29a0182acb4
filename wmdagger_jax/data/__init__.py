"""Data layer: episodes (contract + validation), RLDS on disk (rlds), training windows and action
chunks (windows), host batching (loader), UMI import (umi, extra `umi`).

Submodules are imported explicitly (`from wmdagger_jax.data import rlds`); tensorflow_datasets,
zarr and imagecodecs are imported only inside the functions that need them.
"""

from wmdagger_jax.data.episodes import episode_length, normalize_quaternions, validate_episode

__all__ = ["episode_length", "normalize_quaternions", "validate_episode"]
