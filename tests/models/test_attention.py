"""models/layers.xla_attention (the DiT's attention off cuDNN) against a float64 numpy softmax attention and
against `jax.nn.dot_product_attention`'s XLA path, which it replaced: outputs and gradients, float32 and
bfloat16, and logits large enough to overflow an unshifted exp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from wmdagger_jax.models import layers


def _numpy_attention(q, k, v):
  q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
  s = np.einsum("bnhd,bmhd->bhnm", q, k) / np.sqrt(q.shape[-1])
  w = np.exp(s - s.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  return np.einsum("bhnm,bmhd->bnhd", w, v)


def _qkv(shape=(2, 24, 3, 8), scale=1.0, seed=0):
  r = np.random.default_rng(seed)
  return [jnp.asarray(scale * r.normal(size=shape), jnp.float32) for _ in range(3)]


def test_xla_attention_equals_numpy_and_jax_float32():
  q, k, v = _qkv()
  got = np.asarray(jax.jit(layers.xla_attention)(q, k, v))
  np.testing.assert_allclose(got, _numpy_attention(q, k, v), rtol=1e-5, atol=1e-6)
  ref = np.asarray(jax.nn.dot_product_attention(q, k, v, implementation="xla"))
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-6)


def test_xla_attention_gradients_equal_jax():
  q, k, v = _qkv(seed=1)
  w = jnp.asarray(np.random.default_rng(2).normal(size=q.shape), jnp.float32)

  def grads(fn):
    return jax.jit(jax.grad(lambda q, k, v: jnp.sum(w * fn(q, k, v)), argnums=(0, 1, 2)))(q, k, v)

  for got, ref in zip(grads(layers.xla_attention),
                      grads(lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation="xla"))):
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-5)


def test_xla_attention_large_logits_stay_finite():
  """Logits of order 1e3 (exp overflows float32 past 88): the max shift keeps every weight finite."""
  q, k, v = _qkv(scale=30.0, seed=3)
  got = np.asarray(layers.xla_attention(q, k, v))
  assert np.isfinite(got).all()
  np.testing.assert_allclose(got, _numpy_attention(q, k, v), rtol=1e-4, atol=1e-3)


def test_xla_attention_bfloat16_within_bfloat16_rounding():
  q, k, v = _qkv(seed=4)
  qb, kb, vb = (a.astype(jnp.bfloat16) for a in (q, k, v))
  got = layers.xla_attention(qb, kb, vb)
  assert got.dtype == jnp.bfloat16
  ref = _numpy_attention(qb.astype(jnp.float32), kb.astype(jnp.float32), vb.astype(jnp.float32))
  jax_ref = np.asarray(jax.nn.dot_product_attention(qb, kb, vb, implementation="xla").astype(jnp.float32))
  err, jax_err = (np.abs(np.asarray(x, np.float64) - ref).max() for x in (got.astype(jnp.float32), jax_ref))
  assert err <= max(2 * jax_err, 2 ** -8), (err, jax_err)  # no worse than JAX's own bf16 path


@pytest.mark.parametrize("impl", ["xla", None])
def test_attention_module_routes_to_the_resolved_implementation(impl, monkeypatch):
  """Attention(implementation="xla") runs xla_attention, None runs jax.nn.dot_product_attention; both give
  the DiT's block the same output within float32 rounding."""
  calls = []
  real = layers.xla_attention
  monkeypatch.setattr(layers, "xla_attention", lambda *a: calls.append("xla") or real(*a))
  attn = layers.Attention(24, 3, dtype=jnp.float32, rngs=nnx.Rngs(0), implementation=impl)
  x = jnp.asarray(np.random.default_rng(5).normal(size=(2, 10, 24)), jnp.float32)
  out = np.asarray(attn(x))
  assert calls == (["xla"] if impl == "xla" else [])
  other = nnx.merge(*nnx.split(attn))
  other.implementation = None if impl == "xla" else "xla"
  np.testing.assert_allclose(out, np.asarray(other(x)), rtol=1e-5, atol=1e-6)
