"""Convolutional KL-VAE: the frame tokenizer of the world model (Flax NNX).

image uint8 [B, H, W, 3] -> pixels in [-1, 1] -> encoder -> (mean, logvar) [B, H/f, W/f, C]
(f = downsample, 4 or 8) -> decoder -> pixels [B, H, W, 3] in [-1, 1].

`TokenizerSpec.kind = "pixels"` (config `tokenizer.kind`, a departure from the paper's latent model):
no network and no weights; the "latents" are the pixels in [-1, 1] themselves (f = 1, C = 3), so the
world model's DiT works in pixel space (as DIAMOND does at 64 px) with no tokenizer ceiling; pick its
`world_model.patch_size` for the token count (8 at 64 px gives the 8 x 8 tokens a frame of the latent
model at f = 4, patch 2).

The world model works on *normalised* latents (latent - shift) / scale, with shift/scale the per-channel
mean/std of the posterior means over the training frames (stored with the checkpoint in
`LatentStats`), so that they are ~unit variance like the flow's noise.

Loading user weights: any encoder/decoder with the same nnx state tree can be restored into
`VAE(...)` through `nnx.update(model, state)`; the pipeline stage stores the state with orbax.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax.models.layers import ResBlock, _groups


KINDS = ("vae", "pixels")


@dataclasses.dataclass(frozen=True)
class TokenizerSpec:
  """The VAE's hyper-parameters: downsample f (image -> latent grid), latent channels C, base width;
  kind "vae" (the KL-VAE) or "pixels" (no network: f = 1, C = 3, the module docstring)."""

  downsample: int = 4
  latent_channels: int = 4
  base_channels: int = 32
  dtype: str = "float32"
  kind: str = "vae"

  def __post_init__(self):
    if self.kind not in KINDS:
      raise ValueError(f"tokenizer.kind={self.kind!r}; expected one of {KINDS}")
    if self.kind == "pixels" and (self.downsample, self.latent_channels) != (1, 3):
      raise ValueError(f"a 'pixels' tokenizer has downsample 1 and 3 latent channels (the RGB pixels), "
                       f"got downsample={self.downsample}, latent_channels={self.latent_channels}")

  @classmethod
  def from_config(cls, cfg, dtype: str = "float32") -> "TokenizerSpec":
    """From the config section `tokenizer`; kind "pixels" ignores downsample / latent_channels (1, 3)."""
    kind = str(cfg.get("kind", "vae"))
    if kind == "pixels":
      return cls(downsample=1, latent_channels=3, base_channels=int(cfg.base_channels), dtype=dtype, kind=kind)
    return cls(downsample=int(cfg.downsample), latent_channels=int(cfg.latent_channels),
               base_channels=int(cfg.base_channels), dtype=dtype, kind=kind)

  def to_dict(self) -> dict:
    """JSON-able fields (tokenizer.json's "spec"); `from_dict` inverts it."""
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict) -> "TokenizerSpec":
    return cls(**d)

  def levels(self) -> int:
    n = int(round(math.log2(self.downsample)))
    if 2 ** n != self.downsample or n < 1:
      raise ValueError(f"tokenizer.downsample must be a power of two >= 2, got {self.downsample}")
    return n

  def channels(self) -> list[int]:
    """Width per resolution level (level 0 is full resolution), capped at 4x base."""
    return [self.base_channels * min(2 ** i, 4) for i in range(self.levels() + 1)]


class Encoder(nnx.Module):
  def __init__(self, spec: TokenizerSpec, *, rngs: nnx.Rngs):
    dt = jnp.dtype(spec.dtype)
    ch = spec.channels()
    self.conv_in = nnx.Conv(3, ch[0], (3, 3), dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.blocks = nnx.List()
    self.downs = nnx.List()
    for i in range(spec.levels()):
      self.blocks.append(ResBlock(ch[i], ch[i], dtype=dt, rngs=rngs))
      self.downs.append(nnx.Conv(ch[i], ch[i + 1], (3, 3), strides=(2, 2), dtype=dt, param_dtype=jnp.float32,
                                 rngs=rngs))
    self.mid = ResBlock(ch[-1], ch[-1], dtype=dt, rngs=rngs)
    self.norm_out = nnx.GroupNorm(ch[-1], num_groups=_groups(ch[-1]), dtype=dt, param_dtype=jnp.float32,
                                  rngs=rngs)
    self.conv_out = nnx.Conv(ch[-1], 2 * spec.latent_channels, (3, 3), dtype=dt, param_dtype=jnp.float32,
                             rngs=rngs)

  def __call__(self, x):
    h = self.conv_in(x)
    for block, down in zip(self.blocks, self.downs):
      h = down(block(h))
    h = self.conv_out(jax.nn.silu(self.norm_out(self.mid(h))))
    mean, logvar = jnp.split(h.astype(jnp.float32), 2, axis=-1)
    return mean, jnp.clip(logvar, -30.0, 20.0)


class Decoder(nnx.Module):
  def __init__(self, spec: TokenizerSpec, *, rngs: nnx.Rngs):
    dt = jnp.dtype(spec.dtype)
    ch = spec.channels()
    self.conv_in = nnx.Conv(spec.latent_channels, ch[-1], (3, 3), dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.mid = ResBlock(ch[-1], ch[-1], dtype=dt, rngs=rngs)
    self.ups = nnx.List()
    self.blocks = nnx.List()
    for i in reversed(range(spec.levels())):
      self.ups.append(nnx.Conv(ch[i + 1], ch[i], (3, 3), dtype=dt, param_dtype=jnp.float32, rngs=rngs))
      self.blocks.append(ResBlock(ch[i], ch[i], dtype=dt, rngs=rngs))
    self.norm_out = nnx.GroupNorm(ch[0], num_groups=_groups(ch[0]), dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.conv_out = nnx.Conv(ch[0], 3, (3, 3), dtype=dt, param_dtype=jnp.float32, rngs=rngs)

  def __call__(self, z):
    h = self.mid(self.conv_in(z))
    for up, block in zip(self.ups, self.blocks):
      b, hh, ww, c = h.shape
      h = jax.image.resize(h, (b, 2 * hh, 2 * ww, c), method="nearest")
      h = block(up(h))
    return self.conv_out(jax.nn.silu(self.norm_out(h))).astype(jnp.float32)


PIXEL_LOGVAR = -30.0  # the "pixels" kind's posterior: the pixels themselves, a variance of e^-30 (the clip floor)


class VAE(nnx.Module):
  """encode(pixels [-1,1] [B,H,W,3]) -> (mean, logvar) [B,h,w,C]; decode(z [B,h,w,C]) -> pixels.
  With spec.kind "pixels" it has no parameters: encode is (x, PIXEL_LOGVAR), decode the identity."""

  def __init__(self, spec: TokenizerSpec, *, rngs: nnx.Rngs):
    self.spec = spec
    if spec.kind == "vae":
      self.encoder = Encoder(spec, rngs=rngs)
      self.decoder = Decoder(spec, rngs=rngs)

  @property
  def trainable(self) -> bool:
    """False for the "pixels" kind (nothing to train or save)."""
    return self.spec.kind == "vae"

  def encode(self, x):
    if not self.trainable:
      x = jnp.asarray(x, jnp.float32)
      return x, jnp.full_like(x, PIXEL_LOGVAR)
    return self.encoder(x)

  def decode(self, z):
    if not self.trainable:
      return jnp.asarray(z, jnp.float32)
    return self.decoder(z)

  def __call__(self, x, rng):
    mean, logvar = self.encode(x)
    z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(rng, mean.shape)
    return self.decode(z), mean, logvar


def to_pixels(image_u8):
  """uint8 [..., 3] -> float32 in [-1, 1]."""
  return jnp.asarray(image_u8, jnp.float32) / 127.5 - 1.0


def to_uint8(x):
  """float in [-1, 1] -> uint8 (clipped)."""
  return jnp.clip(jnp.round((x + 1.0) * 127.5), 0, 255).astype(jnp.uint8)


def round_trip(model: VAE, image_u8):
  """decode(encode(x)) of uint8 frames [..., H, W, 3] -> uint8, through the posterior mean: the round trip
  every world-model frame goes through (jnp, jit-able; the latent normalisation cancels out)."""
  x = jnp.asarray(image_u8)
  flat = x.reshape((-1,) + x.shape[-3:])
  out = to_uint8(model.decode(model.encode(to_pixels(flat))[0]))
  return out.reshape(x.shape)


def _image_gradients(x):
  return x[:, 1:, :, :] - x[:, :-1, :, :], x[:, :, 1:, :] - x[:, :, :-1, :]


def vae_loss(model: VAE, images_u8, rng, *, kl_weight: float, edge_weight: float, recon: str = "l1"):
  """Scalar loss and metrics for a batch of frames uint8 [B, H, W, 3].

  recon: "l1" or "l2" per pixel (mean); KL to N(0, I) per latent element (mean), weighted by kl_weight;
  edge: L1 between image gradients of reconstruction and target (sharpness without a perceptual net).
  """
  x = to_pixels(images_u8)
  rec, mean, logvar = model(x, rng)
  diff = rec - x
  rec_loss = jnp.mean(jnp.abs(diff)) if recon == "l1" else jnp.mean(jnp.square(diff))
  kl = 0.5 * jnp.mean(jnp.square(mean) + jnp.exp(logvar) - 1.0 - logvar)
  gy_r, gx_r = _image_gradients(rec)
  gy_x, gx_x = _image_gradients(x)
  edge = 0.5 * (jnp.mean(jnp.abs(gy_r - gy_x)) + jnp.mean(jnp.abs(gx_r - gx_x)))
  loss = rec_loss + kl_weight * kl + edge_weight * edge
  mse = jnp.mean(jnp.square(diff))
  psnr = 10.0 * jnp.log10(4.0 / jnp.maximum(mse, 1e-10))  # range [-1, 1] -> peak^2 = 4
  return loss, {"loss": loss, "recon": rec_loss, "kl": kl, "edge": edge, "psnr": psnr}


@dataclasses.dataclass(frozen=True)
class LatentStats:
  """Per-channel shift and scale of the posterior means: normalised = (mean - shift) / scale."""
  shift: tuple
  scale: tuple

  def to_dict(self):
    return {"shift": list(map(float, self.shift)), "scale": list(map(float, self.scale))}

  @classmethod
  def from_dict(cls, d):
    return cls(tuple(d["shift"]), tuple(d["scale"]))

  @classmethod
  def identity(cls, channels: int):
    return cls((0.0,) * channels, (1.0,) * channels)

  def normalize(self, z):
    return (z - jnp.asarray(self.shift, z.dtype)) / jnp.asarray(self.scale, z.dtype)

  def denormalize(self, z):
    return z * jnp.asarray(self.scale, z.dtype) + jnp.asarray(self.shift, z.dtype)


def latent_stats(means: np.ndarray) -> LatentStats:
  """From posterior means [N, h, w, C] of training frames."""
  m = np.asarray(means, np.float64).reshape(-1, means.shape[-1])
  return LatentStats(tuple(m.mean(0)), tuple(np.maximum(m.std(0), 1e-6)))
