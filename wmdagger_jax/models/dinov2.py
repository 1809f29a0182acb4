"""DINOv2 ViT (ViT-S/14 by default, with or without register tokens) in Flax NNX, for the filter.

The network follows `transformers`' `Dinov2Model` / `Dinov2WithRegistersModel` exactly (pre-norm blocks,
LayerScale, exact GELU, LayerNorm eps 1e-6, qkv bias), so a user's `facebook/dinov2-small` (or
`facebook/dinov2-with-registers-small`) `model.safetensors` converts one to one
(`models/dinov2_convert.py`; verified against transformers' torch model in tests/models/test_dinov2.py).
Position embeddings are stored for ONE input resolution (default 224 px = a 16x16 grid), resized from
the checkpoint's 37x37 grid at conversion time with torch's bicubic kernel, as transformers does at run
time. Token order: [cls, registers (no position embedding), patches].

Functional use (docs/DESIGN.md): `graphdef, state = nnx.split(model)` once, then
`embed_fn(graphdef, state, images)` under `jax.jit`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from wmdagger_jax.models import layers

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclasses.dataclass(frozen=True)
class Dinov2Config:
  """ViT-S/14 defaults. image_size: the input side (pixels) the position embeddings are stored for."""
  hidden_size: int = 384
  num_layers: int = 12
  num_heads: int = 6
  mlp_ratio: float = 4.0
  patch_size: int = 14
  image_size: int = 224
  num_registers: int = 0      # 4 for the with-registers variant
  layer_norm_eps: float = 1e-6
  dtype: str = "float32"      # compute dtype ("bfloat16" on a GPU: ~2x the images/s); parameters stay float32
  attention_impl: str = "auto"  # layers.attention_implementation: cuDNN's flash attention on a GPU in 16 bits

  @property
  def grid(self) -> int:
    return self.image_size // self.patch_size

  @property
  def mlp_size(self) -> int:
    return int(self.hidden_size * self.mlp_ratio)


def _dense(din, dout, rngs, dtype="float32"):
  return nnx.Linear(din, dout, kernel_init=nnx.initializers.truncated_normal(0.02), dtype=jnp.dtype(dtype),
                    param_dtype=jnp.float32, rngs=rngs)


class Attention(nnx.Module):
  def __init__(self, cfg: Dinov2Config, rngs: nnx.Rngs):
    d = cfg.hidden_size
    self.num_heads = cfg.num_heads
    self.implementation = cfg.attention_impl
    dt = cfg.dtype
    self.query, self.key, self.value = _dense(d, d, rngs, dt), _dense(d, d, rngs, dt), _dense(d, d, rngs, dt)
    self.out = _dense(d, d, rngs, dt)

  def __call__(self, x):  # [B, N, D]
    b, n, d = x.shape
    h = self.num_heads
    split = lambda y: y.reshape(b, n, h, d // h)  # noqa: E731
    q, k, v = split(self.query(x)), split(self.key(x)), split(self.value(x))
    impl = layers.attention_implementation(self.implementation, q.dtype, d // h)
    return self.out(layers.dot_product_attention(q, k, v, impl).reshape(b, n, d))


class Block(nnx.Module):
  def __init__(self, cfg: Dinov2Config, rngs: nnx.Rngs):
    d, dt = cfg.hidden_size, jnp.dtype(cfg.dtype)
    self.norm1 = nnx.LayerNorm(d, epsilon=cfg.layer_norm_eps, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.attn = Attention(cfg, rngs)
    self.ls1 = nnx.Param(jnp.ones((d,)))
    self.norm2 = nnx.LayerNorm(d, epsilon=cfg.layer_norm_eps, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.fc1 = _dense(d, cfg.mlp_size, rngs, cfg.dtype)
    self.fc2 = _dense(cfg.mlp_size, d, rngs, cfg.dtype)
    self.ls2 = nnx.Param(jnp.ones((d,)))

  def __call__(self, x):
    x = x + (self.attn(self.norm1(x)) * self.ls1[...]).astype(x.dtype)
    return x + (self.fc2(jax.nn.gelu(self.fc1(self.norm2(x)), approximate=False)) * self.ls2[...]).astype(x.dtype)


class Dinov2(nnx.Module):
  """DINOv2 ViT. `__call__(pixels [B, S, S, 3] ImageNet-normalised float) -> last hidden state
  [B, 1 + R + S/14 * S/14, D]` (after the final LayerNorm); `cls(pixels) -> [B, D]`."""

  def __init__(self, cfg: Dinov2Config = Dinov2Config(), *, rngs: nnx.Rngs):
    self.cfg = cfg
    d, p = cfg.hidden_size, cfg.patch_size
    self.patch_embed = nnx.Conv(3, d, (p, p), (p, p), padding="VALID", dtype=jnp.dtype(cfg.dtype),
                                param_dtype=jnp.float32, rngs=rngs)
    init = nnx.initializers.truncated_normal(0.02)
    self.cls_token = nnx.Param(init(rngs.params(), (1, 1, d)))
    self.pos_embed = nnx.Param(init(rngs.params(), (1, 1 + cfg.grid * cfg.grid, d)))
    self.register_tokens = nnx.Param(jnp.zeros((1, cfg.num_registers, d)))
    self.blocks = nnx.List([Block(cfg, rngs) for _ in range(cfg.num_layers)])
    self.norm = nnx.LayerNorm(d, epsilon=cfg.layer_norm_eps, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.float32,
                              rngs=rngs)

  def __call__(self, pixels):
    cfg = self.cfg
    if pixels.shape[1:] != (cfg.image_size, cfg.image_size, 3):
      raise ValueError(f"Dinov2 expects pixels [B, {cfg.image_size}, {cfg.image_size}, 3] (the resolution its "
                       f"position embeddings were converted for), got {pixels.shape}")
    b = pixels.shape[0]
    x = self.patch_embed(pixels).reshape(b, cfg.grid * cfg.grid, cfg.hidden_size)  # row-major patches
    cls = jnp.broadcast_to(self.cls_token[...], (b, 1, cfg.hidden_size))
    x = (jnp.concatenate([cls.astype(x.dtype), x], axis=1) + self.pos_embed[...]).astype(x.dtype)
    if cfg.num_registers:
      reg = jnp.broadcast_to(self.register_tokens[...], (b, cfg.num_registers, cfg.hidden_size)).astype(x.dtype)
      x = jnp.concatenate([x[:, :1], reg, x[:, 1:]], axis=1)
    for blk in self.blocks:
      x = blk(x)
    return self.norm(x).astype(jnp.float32)

  def cls(self, pixels):
    return self(pixels)[:, 0]


def preprocess(images, image_size: int = 224):
  """uint8 [B, H, W, 3] -> ImageNet-normalised float32 [B, image_size, image_size, 3].

  The whole frame is resized (bilinear, antialiased when shrinking; no crop: the eye-in-hand frame is
  compared whole) to the model's resolution, scaled to [0, 1] and normalised with ImageNet's mean/std.
  """
  if images.ndim != 4 or images.shape[-1] != 3:
    raise ValueError(f"images must be [B, H, W, 3] uint8, got {images.shape} {images.dtype}")
  x = images.astype(jnp.float32) / 255.0
  if images.shape[1:3] != (image_size, image_size):
    x = jax.image.resize(x, (x.shape[0], image_size, image_size, 3), "linear", antialias=True)
  return (x - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)


def embed_fn(graphdef, state, images):
  """CLS embeddings [B, D] of uint8 images [B, H, W, 3] (any H, W; resized). Pure: jit it."""
  model = nnx.merge(graphdef, state)
  return model.cls(preprocess(images, model.cfg.image_size))


def num_params(model: Dinov2) -> int:
  """Parameters as the checkpoint counts them (the unused 1x384 mask token included)."""
  leaves = jax.tree.leaves(nnx.state(model, nnx.Param))
  n = sum(int(x.size) for x in leaves)
  return n + model.cfg.hidden_size  # + mask_token

