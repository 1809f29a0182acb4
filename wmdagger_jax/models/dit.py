"""Video diffusion transformer over latent patches, with per-frame AdaLN noise conditioning (Flax NNX).

Input per call (T = p + q frames, (h, w) the latent grid, C latent channels):
  z    [B, T, h, w, C]  context latents (clean) followed by noised target latents
  cond [B, T, h, w, Cc] the ray-map condition C_geo at latent resolution (Cc = 7)
  lam  [B, T]           noise level per frame (0 for context frames)
  drop [B] or None      1 where the clip's condition is dropped (spec.null_condition: the ray map is
                        zeroed and a learned null embedding joins the AdaLN vector), for classifier-free
                        guidance; None = every clip conditioned
returns the velocity [B, T, h, w, C] (float32); only target frames carry a loss.

Tokens: each frame is cut into (h/P) x (w/P) patches. The condition enters per token by channel
concatenation with the latents before the patch embedding ("concat", as GE-Sim), by a separate patch
embedding added to the tokens ("add"), or both. Position: fixed 2-D sin-cos over the patch grid plus a
learned per-frame embedding. Attention: "full" (every token of the clip attends to every token) or
"factorized" (spatial within a frame, then temporal across frames at the same patch).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from wmdagger_jax.models.layers import Attention, Mlp, modulate, sincos_2d, timestep_embedding

INJECTIONS = ("concat", "add", "both")
ATTENTIONS = ("full", "factorized")


@dataclasses.dataclass(frozen=True)
class DiTSpec:
  latent_channels: int = 4
  cond_channels: int = 7
  latent_hw: tuple = (16, 16)
  num_frames: int = 6
  patch_size: int = 2
  hidden_size: int = 128
  depth: int = 4
  num_heads: int = 4
  mlp_ratio: float = 4.0
  cond_injection: str = "concat"
  attention: str = "full"
  dtype: str = "float32"
  # jax.nn.dot_product_attention implementation: "auto" (cuDNN flash attention on a GPU in bf16, else
  # XLA; layers.attention_implementation), "xla", "cudnn", or None (JAX's default)
  attention_impl: str | None = None
  # a learned "no condition" embedding: the DiT can be trained with the ray map dropped for some clips
  # (world_model.cond_dropout) and sampled with classifier-free guidance on it (world_model.guidance)
  null_condition: bool = False

  def __post_init__(self):
    if self.cond_injection not in INJECTIONS:
      raise ValueError(f"world_model.cond_injection={self.cond_injection!r}; expected one of {INJECTIONS}")
    if self.attention not in ATTENTIONS:
      raise ValueError(f"world_model.attention={self.attention!r}; expected one of {ATTENTIONS}")
    h, w = self.latent_hw
    if h % self.patch_size or w % self.patch_size:
      raise ValueError(f"latent grid {self.latent_hw} is not divisible by world_model.patch_size={self.patch_size}")
    if self.hidden_size % self.num_heads or self.hidden_size % 4:
      raise ValueError(f"world_model.hidden_size={self.hidden_size} must be divisible by num_heads and by 4")

  def to_dict(self) -> dict:
    """JSON-able fields (latent_hw as a list); `from_dict` inverts it."""
    return {**dataclasses.asdict(self), "latent_hw": list(self.latent_hw)}

  @classmethod
  def from_dict(cls, d: dict) -> "DiTSpec":
    return cls(**{**d, "latent_hw": tuple(d["latent_hw"])})

  @property
  def grid(self) -> tuple[int, int]:
    return self.latent_hw[0] // self.patch_size, self.latent_hw[1] // self.patch_size

  @property
  def tokens_per_frame(self) -> int:
    return self.grid[0] * self.grid[1]


def patchify(x, p: int):
  """[B, T, h, w, C] -> [B, T, (h/p)(w/p), p*p*C]."""
  b, t, h, w, c = x.shape
  x = x.reshape(b, t, h // p, p, w // p, p, c).transpose(0, 1, 2, 4, 3, 5, 6)
  return x.reshape(b, t, (h // p) * (w // p), p * p * c)


def unpatchify(x, p: int, h: int, w: int):
  """[B, T, (h/p)(w/p), p*p*C] -> [B, T, h, w, C]."""
  b, t, _, d = x.shape
  c = d // (p * p)
  x = x.reshape(b, t, h // p, w // p, p, p, c).transpose(0, 1, 2, 4, 3, 5, 6)
  return x.reshape(b, t, h, w, c)


def _zeros_linear(d_in, d_out, dtype, rngs):
  return nnx.Linear(d_in, d_out, dtype=dtype, param_dtype=jnp.float32, rngs=rngs,
                    kernel_init=nnx.initializers.zeros, bias_init=nnx.initializers.zeros)


class DiTBlock(nnx.Module):
  """Pre-norm transformer block with AdaLN-Zero modulation from a per-frame vector c [B, T, D]."""

  def __init__(self, spec: DiTSpec, *, rngs: nnx.Rngs):
    d, dt = spec.hidden_size, jnp.dtype(spec.dtype)
    self.factorized = spec.attention == "factorized"
    n_mod = 9 if self.factorized else 6
    self.ada = _zeros_linear(d, n_mod * d, dt, rngs)
    self.n_mod = n_mod
    self.attn = Attention(d, spec.num_heads, dtype=dt, rngs=rngs, implementation=spec.attention_impl)
    if self.factorized:
      self.attn_t = Attention(d, spec.num_heads, dtype=dt, rngs=rngs, implementation=spec.attention_impl)
    self.mlp = Mlp(d, int(d * spec.mlp_ratio), dtype=dt, rngs=rngs)
    self.norm = nnx.LayerNorm(d, use_scale=False, use_bias=False, epsilon=1e-6, dtype=dt, param_dtype=jnp.float32,
                              rngs=rngs)

  def __call__(self, x, c):
    # x [B, T, N, D]; c [B, T, D] -> modulation [B, T, 1, D] per chunk.
    b, t, n, d = x.shape
    mods = jnp.split(self.ada(jax.nn.silu(c))[:, :, None, :], self.n_mod, axis=-1)
    sh1, sc1, g1 = mods[0:3]
    h = modulate(self.norm(x), sh1, sc1)
    if self.factorized:
      h = self.attn(h.reshape(b * t, n, d)).reshape(b, t, n, d)
      x = x + g1 * h
      sh, sc, g = mods[6:9]
      h = modulate(self.norm(x), sh, sc).transpose(0, 2, 1, 3).reshape(b * n, t, d)
      h = self.attn_t(h).reshape(b, n, t, d).transpose(0, 2, 1, 3)
      x = x + g * h
    else:
      h = self.attn(h.reshape(b, t * n, d)).reshape(b, t, n, d)
      x = x + g1 * h
    sh2, sc2, g2 = mods[3:6]
    x = x + g2 * self.mlp(modulate(self.norm(x), sh2, sc2))
    return x


class VideoDiT(nnx.Module):
  """v = VideoDiT(spec)(z, cond, lam); shapes in the module docstring."""

  def __init__(self, spec: DiTSpec, *, rngs: nnx.Rngs):
    self.spec = spec
    d, dt, p = spec.hidden_size, jnp.dtype(spec.dtype), spec.patch_size
    c_in = spec.latent_channels + (spec.cond_channels if spec.cond_injection in ("concat", "both") else 0)
    self.patch_embed = nnx.Linear(p * p * c_in, d, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.cond_embed = (nnx.Linear(p * p * spec.cond_channels, d, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
                       if spec.cond_injection in ("add", "both") else None)
    self.frame_pos = nnx.Param(0.02 * jax.random.normal(rngs.params(), (spec.num_frames, d), jnp.float32))
    self.t_mlp1 = nnx.Linear(256, d, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.t_mlp2 = nnx.Linear(d, d, dtype=dt, param_dtype=jnp.float32, rngs=rngs)
    self.null_embed = nnx.Param(jnp.zeros((d,), jnp.float32)) if spec.null_condition else None
    self.blocks = nnx.List([DiTBlock(spec, rngs=rngs) for _ in range(spec.depth)])
    self.final_norm = nnx.LayerNorm(d, use_scale=False, use_bias=False, epsilon=1e-6, dtype=dt,
                                    param_dtype=jnp.float32, rngs=rngs)
    self.final_ada = _zeros_linear(d, 2 * d, dt, rngs)
    self.final = _zeros_linear(d, p * p * spec.latent_channels, dt, rngs)

  def __call__(self, z, cond, lam, drop=None):
    spec = self.spec
    b, t, h, w, _ = z.shape
    if t != spec.num_frames or (h, w) != tuple(spec.latent_hw):
      raise ValueError(f"VideoDiT built for {spec.num_frames} frames of {spec.latent_hw}, got {t} frames of {(h, w)}")
    if drop is not None and self.null_embed is None:
      raise ValueError("this VideoDiT has no null condition (DiTSpec.null_condition=False): it cannot drop "
                       "the ray map (world_model.cond_dropout = 0)")
    dt, p = jnp.dtype(spec.dtype), spec.patch_size
    if drop is not None:
      cond = cond * (1.0 - jnp.asarray(drop, cond.dtype))[:, None, None, None, None]
    z, cond = z.astype(dt), cond.astype(dt)
    if spec.cond_injection in ("concat", "both"):
      x = self.patch_embed(patchify(jnp.concatenate([z, cond], axis=-1), p))
    else:
      x = self.patch_embed(patchify(z, p))
    if self.cond_embed is not None:
      x = x + self.cond_embed(patchify(cond, p))
    pos = sincos_2d(*spec.grid, spec.hidden_size)[None, None] + self.frame_pos[...][None, :, None, :]
    x = x + pos.astype(dt)  # [B, T, N, D]
    c = self.t_mlp2(jax.nn.silu(self.t_mlp1(timestep_embedding(1000.0 * lam, 256).astype(dt))))  # [B, T, D]
    if drop is not None:
      c = c + (jnp.asarray(drop, jnp.float32)[:, None, None] * self.null_embed[...]).astype(dt)
    for block in self.blocks:
      x = block(x, c)
    sh, sc = jnp.split(self.final_ada(jax.nn.silu(c))[:, :, None, :], 2, axis=-1)
    x = self.final(modulate(self.final_norm(x), sh, sc))
    return unpatchify(x, p, h, w).astype(jnp.float32)


def count_params(state) -> int:
  return int(sum(x.size for x in jax.tree.leaves(state)))


def flops_per_clip(spec: DiTSpec) -> float:
  """Analytic forward FLOPs of one clip (2 per multiply-add): the matmuls of every linear layer plus the
  two attention matmuls (QK^T and AV). Norms, activations and the embedding MLP of lambda are ignored
  (< 1%). A training step costs 3x this (forward + backward)."""
  d, n_f, t = spec.hidden_size, spec.tokens_per_frame, spec.num_frames
  n = n_f * t
  p2 = spec.patch_size ** 2
  c_in = spec.latent_channels + (spec.cond_channels if spec.cond_injection in ("concat", "both") else 0)
  f = 2 * n * p2 * c_in * d
  if spec.cond_injection in ("add", "both"):
    f += 2 * n * p2 * spec.cond_channels * d
  mlp = 2 * 2 * n * d * int(d * spec.mlp_ratio)
  proj = 2 * n * d * 4 * d  # qkv + out
  if spec.attention == "full":
    attn = 2 * 2 * n * n * d
    per_block = proj + attn + mlp
  else:
    attn = 2 * 2 * (t * n_f * n_f + n_f * t * t) * d
    per_block = 2 * proj + attn + mlp
  f += spec.depth * per_block
  f += 2 * n * d * p2 * spec.latent_channels  # final
  return float(f)
