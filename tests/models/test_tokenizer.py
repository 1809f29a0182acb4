"""KL-VAE tokenizer: shapes, loss terms against numpy formulas, latent normalisation, it learns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wmdagger_jax.models.tokenizer import VAE, LatentStats, TokenizerSpec, latent_stats, to_pixels, to_uint8, vae_loss


@pytest.mark.parametrize("f", [4, 8])
def test_shapes(f):
  m = VAE(TokenizerSpec(f, 6, 8), rngs=nnx.Rngs(0))
  mean, logvar = jax.eval_shape(m.encode, jax.ShapeDtypeStruct((2, 32, 48, 3), jnp.float32))
  assert mean.shape == logvar.shape == (2, 32 // f, 48 // f, 6)
  assert jax.eval_shape(m.decode, mean).shape == (2, 32, 48, 3)


def test_loss_terms_match_numpy():
  m = VAE(TokenizerSpec(4, 4, 8), rngs=nnx.Rngs(1))
  img = np.random.default_rng(0).integers(0, 256, (2, 16, 16, 3)).astype(np.uint8)
  rng = jax.random.key(3)
  loss, met = jax.jit(lambda i, r: vae_loss(m, i, r, kl_weight=0.5, edge_weight=0.25, recon="l2"))(img, rng)
  x = img / 127.5 - 1.0
  mean, logvar = map(np.asarray, jax.jit(m.encode)(jnp.asarray(x, jnp.float32)))
  z = mean + np.exp(0.5 * logvar) * np.asarray(jax.random.normal(rng, mean.shape))
  rec = np.asarray(jax.jit(m.decode)(jnp.asarray(z, jnp.float32)))
  l2 = np.mean((rec - x) ** 2)
  kl = 0.5 * np.mean(mean ** 2 + np.exp(logvar) - 1 - logvar)
  edge = 0.5 * (np.mean(np.abs(np.diff(rec, axis=1) - np.diff(x, axis=1)))
                + np.mean(np.abs(np.diff(rec, axis=2) - np.diff(x, axis=2))))
  np.testing.assert_allclose([met["recon"], met["kl"], met["edge"]], [l2, kl, edge], rtol=1e-4)
  np.testing.assert_allclose(float(loss), l2 + 0.5 * kl + 0.25 * edge, rtol=1e-4)


def test_pixels_roundtrip_and_stats():
  u = np.arange(256, dtype=np.uint8).reshape(1, 16, 16, 1).repeat(3, -1)
  np.testing.assert_array_equal(np.asarray(to_uint8(to_pixels(u))), u)
  means = np.random.default_rng(0).normal([1.0, -2.0], [3.0, 0.5], (500, 4, 4, 2))
  st = latent_stats(means)
  z = np.asarray(st.normalize(jnp.asarray(means, jnp.float32)))
  np.testing.assert_allclose(z.reshape(-1, 2).mean(0), 0, atol=1e-4)
  np.testing.assert_allclose(z.reshape(-1, 2).std(0), 1, atol=1e-4)
  np.testing.assert_allclose(np.asarray(st.denormalize(jnp.asarray(z))), means, atol=1e-4)
  assert LatentStats.from_dict(st.to_dict()) == LatentStats(tuple(map(float, st.shift)), tuple(map(float, st.scale)))


@pytest.mark.slow
def test_training_reduces_reconstruction_error():
  import optax
  imgs = np.zeros((4, 16, 16, 3), np.uint8)
  imgs[:, 4:12, 4:12] = [[[200, 50, 20]]]
  imgs[1, :, :8, 2] = 255
  imgs[2, 8:, :, 1] = 128
  m = VAE(TokenizerSpec(4, 4, 8), rngs=nnx.Rngs(0))
  graphdef, params = nnx.split(m, nnx.Param)
  opt = optax.adam(3e-3)
  opt_state = opt.init(params)

  @jax.jit
  def step(params, opt_state, rng):
    (loss, met), g = jax.value_and_grad(
        lambda p: vae_loss(nnx.merge(graphdef, p), imgs, rng, kl_weight=1e-6, edge_weight=0.1), has_aux=True)(params)
    upd, opt_state = opt.update(g, opt_state)
    return optax.apply_updates(params, upd), opt_state, met

  first = None
  for i in range(150):
    params, opt_state, met = step(params, opt_state, jax.random.key(i))
    first = float(met["psnr"]) if first is None else first
  assert float(met["psnr"]) > first + 8.0, (first, float(met["psnr"]))
