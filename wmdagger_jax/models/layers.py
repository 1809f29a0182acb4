"""Building blocks shared by the tokenizer, the video DiT and (optionally) the policy. Flax NNX.

Parameters are float32; `dtype` is the compute dtype (bfloat16 on GPU). Shapes in comments:
B batch, N tokens, D width, H heads.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx


def timestep_embedding(t, dim: int, max_period: float = 10000.0):
  """Sinusoidal embedding of scalars t [...] (here lambda * 1000) -> [..., dim] float32."""
  half = dim // 2
  freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
  args = jnp.asarray(t, jnp.float32)[..., None] * freqs
  emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
  if dim % 2:
    emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
  return emb


def sincos_2d(h: int, w: int, dim: int):
  """Fixed 2-D sin-cos position embedding [h * w, dim] (MAE / DiT), row-major over (y, x)."""
  if dim % 4:
    raise ValueError(f"sincos_2d needs dim divisible by 4, got {dim}")
  ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
  ey = timestep_embedding(ys.reshape(-1), dim // 2, max_period=10000.0)
  ex = timestep_embedding(xs.reshape(-1), dim // 2, max_period=10000.0)
  return jnp.concatenate([ey, ex], axis=-1)


def modulate(x, shift, scale):
  """AdaLN: x * (1 + scale) + shift, with shift/scale broadcast over tokens."""
  return x * (1.0 + scale) + shift


class Mlp(nnx.Module):
  def __init__(self, dim: int, hidden: int, *, dtype, rngs: nnx.Rngs):
    self.fc1 = nnx.Linear(dim, hidden, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.fc2 = nnx.Linear(hidden, dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

  def __call__(self, x):
    return self.fc2(jax.nn.gelu(self.fc1(x), approximate=True))


_CUDNN_OK: dict = {}  # (head_dim, dtype) -> whether cuDNN attention compiles and runs on this machine


def _cudnn_works(head_dim: int, dtype) -> bool:
  """Runs cuDNN attention once on a small input of this head width and dtype (cached): a cuDNN or
  driver that cannot run it is found here, not in the middle of a training stage's compile."""
  key = (int(head_dim), jnp.dtype(dtype).name)
  if key not in _CUDNN_OK:
    try:
      # evaluated now, also when called while a model is being traced (else it would be staged into
      # the traced program and a failure would surface only when that program compiles)
      with jax.ensure_compile_time_eval():
        x = jnp.ones((1, 128, 1, head_dim), dtype)
        out = jax.jit(lambda a: jax.nn.dot_product_attention(a, a, a, implementation="cudnn"))(x)
        jax.block_until_ready(out)
      _CUDNN_OK[key] = True
    except Exception as e:  # noqa: BLE001  (any failure means: use XLA's attention)
      print(f"cuDNN attention unavailable for head_dim={head_dim} {key[1]} ({type(e).__name__}: "
            f"{str(e).splitlines()[0][:200]}); using XLA's attention")
      _CUDNN_OK[key] = False
  return _CUDNN_OK[key]


def attention_implementation(implementation: str | None, dtype, head_dim: int = 64) -> str | None:
  """The attention implementation for a requested one: "auto" is cuDNN's fused flash attention on a
  GPU backend for 16-bit inputs when it runs here (`_cudnn_works`; it materialises no N x N score
  matrix) and "xla" (`xla_attention`) otherwise; None / "xla" / "cudnn" are passed through (None:
  `jax.nn.dot_product_attention`'s own default, its XLA path today)."""
  if implementation == "cudnn" and jax.default_backend() != "gpu":
    return "xla"  # a model saved on a GPU with cuDNN attention, loaded where there is none
  if implementation != "auto":
    return implementation
  half = jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))
  return "cudnn" if half and jax.default_backend() == "gpu" and _cudnn_works(head_dim, dtype) else "xla"


def xla_attention(q, k, v):
  """softmax(q k^T / sqrt(Dh)) v for q, k, v [B, N, H, Dh] -> [B, N, H, Dh], normalised after the
  value product: exp(s - max s) v / sum exp(s - max s). Equal to `jax.nn.dot_product_attention`'s XLA
  path up to rounding (tests/models/test_attention.py), with two fewer passes over the N x N scores
  (no division of the N x N weights, none in its gradient); the max is a constant of the gradient (the
  result does not depend on it). The scores, their exp and the row sums are float32 for 16-bit inputs;
  the weights enter the value product in v's dtype, as in JAX's path. On 2 CPU cores the tiny DiT's
  train step takes 0.86x the time of JAX's path (BENCHMARKS.md)."""
  scale = q.shape[-1] ** -0.5
  s = jnp.einsum("bnhd,bmhd->bhnm", q, k, preferred_element_type=jnp.float32) * scale
  e = jnp.exp(s - jax.lax.stop_gradient(jnp.max(s, axis=-1, keepdims=True)))
  out = jnp.einsum("bhnm,bmhd->bnhd", e.astype(v.dtype), v, preferred_element_type=jnp.float32)
  denom = jnp.sum(e, axis=-1).transpose(0, 2, 1)[..., None]  # [B, N, H, 1]
  return (out / denom).astype(q.dtype)


def dot_product_attention(q, k, v, implementation: str | None):
  """q, k, v [B, N, H, Dh] -> [B, N, H, Dh] through a resolved implementation (`attention_implementation`):
  "xla" is `xla_attention`, the others (None, "cudnn") `jax.nn.dot_product_attention`'s."""
  if implementation == "xla":
    return xla_attention(q, k, v)
  return jax.nn.dot_product_attention(q, k, v, implementation=implementation)


class Attention(nnx.Module):
  """Multi-head self-attention through `dot_product_attention` (cuDNN's flash attention where available,
  `attention_implementation`).

  x [B, N, D] -> [B, N, D]. q/k are RMS-normalised per head (QK-norm, stable in bf16).
  """

  def __init__(self, dim: int, num_heads: int, *, dtype, rngs: nnx.Rngs, implementation: str | None = None):
    if dim % num_heads:
      raise ValueError(f"attention width {dim} is not divisible by num_heads={num_heads}")
    self.num_heads = num_heads
    self.head_dim = dim // num_heads
    self.implementation = implementation
    self.qkv = nnx.Linear(dim, 3 * dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.q_norm = nnx.RMSNorm(self.head_dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.k_norm = nnx.RMSNorm(self.head_dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.proj = nnx.Linear(dim, dim, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)

  def __call__(self, x):
    b, n, _ = x.shape
    qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, N, H, Dh]
    q, k = self.q_norm(q), self.k_norm(k)
    impl = attention_implementation(self.implementation, q.dtype, self.head_dim)
    out = dot_product_attention(q, k, v.astype(q.dtype), impl)
    return self.proj(out.reshape(b, n, -1))


class ResBlock(nnx.Module):
  """GroupNorm-SiLU-Conv x2 residual block for the convolutional VAE. x [B, H, W, C_in] -> C_out."""

  def __init__(self, c_in: int, c_out: int, *, dtype, rngs: nnx.Rngs):
    g_in, g_out = _groups(c_in), _groups(c_out)
    self.norm1 = nnx.GroupNorm(c_in, num_groups=g_in, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.conv1 = nnx.Conv(c_in, c_out, (3, 3), dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.norm2 = nnx.GroupNorm(c_out, num_groups=g_out, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.conv2 = nnx.Conv(c_out, c_out, (3, 3), dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
    self.skip = (nnx.Conv(c_in, c_out, (1, 1), dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
                 if c_in != c_out else None)

  def __call__(self, x):
    h = self.conv1(jax.nn.silu(self.norm1(x)))
    h = self.conv2(jax.nn.silu(self.norm2(h)))
    return h + (self.skip(x) if self.skip is not None else x)


def _groups(c: int) -> int:
  for g in (32, 16, 8, 4, 2, 1):
    if c % g == 0 and c // g >= 2 or g == 1:
      return g
  return 1
