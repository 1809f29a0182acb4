"""The policy network's pure functions: masked MSE vs numpy, augmentation vs a brute-force crop search."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmdagger_jax.models import policy as pm


def test_masked_mse_matches_numpy():
  r = np.random.default_rng(0)
  pred, tgt = r.normal(size=(5, 4, 10)), r.normal(size=(5, 4, 10))
  mask = r.random((5, 4)) > 0.3
  ref = sum(((pred[b, i] - tgt[b, i]) ** 2).sum() for b in range(5) for i in range(4) if mask[b, i]) / mask.sum()
  got = float(pm.masked_mse(jnp.asarray(pred, jnp.float32), jnp.asarray(tgt, jnp.float32), jnp.asarray(mask)))
  assert got == pytest.approx(ref, rel=1e-5)
  # no padding: the paper's E[1/H sum_i ||.||^2]
  full = float(pm.masked_mse(jnp.asarray(pred), jnp.asarray(tgt), jnp.ones((5, 4))))
  assert full == pytest.approx(np.mean(((pred - tgt) ** 2).sum(-1)), rel=1e-5)


def test_augment_shift_is_an_edge_padded_crop():
  r = np.random.default_rng(1)
  imgs = r.integers(0, 256, (4, 16, 16, 3)).astype(np.uint8)
  assert np.allclose(pm.augment(jax.random.key(0), jnp.asarray(imgs), 0, 0.0), imgs / 255.0)
  out = np.asarray(pm.augment(jax.random.key(3), jnp.asarray(imgs), 3, 0.0))
  offsets = []
  for b in range(4):
    padded = np.pad(imgs[b], ((3, 3), (3, 3), (0, 0)), mode="edge") / 255.0
    hits = [(dy, dx) for dy in range(7) for dx in range(7)
            if np.allclose(padded[dy:dy + 16, dx:dx + 16], out[b], atol=1e-6)]
    assert hits, f"image {b} is no crop of its edge-padded original"
    offsets.append(hits[0])
  assert len(set(offsets)) > 1  # offsets differ per image
  jit = np.asarray(pm.augment(jax.random.key(3), jnp.asarray(imgs), 0, 0.3))
  assert jit.min() >= 0 and jit.max() <= 1 and not np.allclose(jit, imgs / 255.0)
