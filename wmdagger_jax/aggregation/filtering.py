"""Consistency-guided filter (paper: "Consistency-Guided Filtering Module").

A synthesised clip is kept when the embedding of its terminal frame Î_{2k} (back at the pivot pose) is
close, by cosine similarity, to the embedding of the real frame I_m at the same viewpoint. Threshold
(`filter.threshold`): "mean" = the mean similarity of the clips being filtered (the paper's adaptive
threshold: below-average clips are discarded), "quantile" (`filter.quantile` of the similarities),
"fixed" (`filter.value`) or "none" (keep all: the "w/o Filter" ablation). A clip is kept when
similarity >= threshold. With `filter.groups = "phase"` (a departure from the paper) the threshold is
computed within each group of clips whose pivot lies in the same 1/`filter.phase_bins` of its demo
(`phase_groups`): on 5-shot push the shared above-mean threshold kept 17.5 % of the clips pivoting in
a demo's first quarter and 91 % of those in its second (RESULTS.md), though few of them truly diverged:
the frames of the approach score lower. Per phase, each part of the task keeps its better clips.

Encoders (`filter.encoder`): "dinov2" (CLS token of DINOv2 ViT-S/14, the paper's; needs the user's
`filter.dinov2_weights`), and fallbacks usable without downloaded weights:
  "pixels"     the frame area-downsampled to 16x16, each image centred and scaled to unit norm, so
               cosine similarity = Pearson correlation of the low-pass images;
  "tokenizer"  the trained VAE's normalised posterior-mean latent [h, w, C], flattened (spatial layout
               kept: mean pooling would leave C numbers and no notion of where things are).
"auto" picks "dinov2" when `filter.dinov2_weights` is set, else `filter.fallback`. The chosen name is
recorded in every output. A randomly initialised DINOv2 is not offered as a fallback unless measured
to help: the filter stage measures it ("dinov2_random" in `filter.candidates`) against the simulator's
ground truth beside the fallbacks (precision/recall, AUROC, Spearman of similarity vs terminal PSNR;
aggregation/fidelity.py); what they measured so far is in BENCHMARKS.md.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax.models import dinov2, dinov2_convert

ENCODERS = ("dinov2", "tokenizer", "pixels")
THRESHOLDS = ("mean", "quantile", "fixed", "none")
GROUPINGS = ("none", "phase")
PIXEL_GRID = 16


def cosine_similarity(a, b, eps: float = 1e-8):
  """Row-wise cosine similarity of embeddings a, b [N, D] -> [N] (in [-1, 1])."""
  a = jnp.asarray(a, jnp.float32)
  b = jnp.asarray(b, jnp.float32)
  num = jnp.sum(a * b, axis=-1)
  return num / jnp.maximum(jnp.linalg.norm(a, axis=-1) * jnp.linalg.norm(b, axis=-1), eps)


def threshold_value(similarity, mode: str, *, quantile: float = 0.5, value: float = 0.0) -> float:
  """The similarity threshold for `mode` over similarities [N] (numpy); -inf for "none"."""
  s = np.asarray(similarity, np.float64)
  if mode not in THRESHOLDS:
    raise ValueError(f"filter.threshold={mode!r} is invalid: expected one of {THRESHOLDS}")
  if mode == "none":
    return -np.inf
  if s.size == 0:
    raise ValueError("cannot filter an empty set of clips")
  if mode == "mean":
    return float(s.mean())
  if mode == "quantile":
    if not 0.0 <= quantile <= 1.0:
      raise ValueError(f"filter.quantile={quantile} must be in [0, 1]")
    return float(np.quantile(s, quantile))
  return float(value)


def phase_groups(pivot, episode_length, bins: int) -> np.ndarray:
  """The phase bin int [N] of each clip: floor(bins x m / T), m its pivot and T its demo's length
  (so bin b holds the pivots in [b T / bins, (b + 1) T / bins)). ValueError for a pivot outside its demo."""
  m, T = np.asarray(pivot, np.int64), np.asarray(episode_length, np.int64)
  if int(bins) < 1:
    raise ValueError(f"filter.phase_bins={bins} must be >= 1")
  if m.shape != T.shape:
    raise ValueError(f"pivot {m.shape} and episode_length {T.shape} must have one entry per clip")
  bad = (m < 0) | (m >= T)
  if bad.any():
    i = int(np.flatnonzero(bad)[0])
    raise ValueError(f"{int(bad.sum())} clips pivot outside their demo (clip {i}: pivot {int(m[i])}, demo length "
                     f"{int(T[i])}): the plan and the demos are not of the same run")
  return (int(bins) * m) // T


def filter_clips(similarity, mode: str, *, quantile: float = 0.5, value: float = 0.0,
                 groups=None) -> tuple[np.ndarray, dict]:
  """keep mask [N] bool (similarity >= threshold) and statistics (JSON-able). ValueError when a
  similarity is NaN/inf (a NaN mean threshold would keep no clip). groups: None (one threshold for
  every clip) or int [N], the threshold of `mode` then computed within each group (e.g. `phase_groups`);
  the statistics hold each group's threshold, clips and kept clips, and "threshold" is None."""
  s = np.asarray(similarity, np.float64)
  if not np.isfinite(s).all():
    raise ValueError(f"{int((~np.isfinite(s)).sum())} of {s.size} similarities are not finite (NaN/inf): the "
                     f"clips cannot be ranked")
  per_group = None
  if groups is None:
    thr = threshold_value(s, mode, quantile=quantile, value=value)
    keep = s >= thr
  else:
    g = np.asarray(groups)
    if g.shape != s.shape:
      raise ValueError(f"groups {g.shape} must have one entry per similarity {s.shape}")
    keep, per_group, thr = np.zeros(s.shape, bool), {}, np.nan
    for gid in np.unique(g):
      sel = g == gid
      t = threshold_value(s[sel], mode, quantile=quantile, value=value)
      keep[sel] = s[sel] >= t
      per_group[str(int(gid))] = {"threshold": None if not np.isfinite(t) else t, "num_clips": int(sel.sum()),
                                  "num_kept": int(keep[sel].sum())}
  stats = {"threshold_mode": mode, "threshold": None if not np.isfinite(thr) else thr,
           "num_clips": int(s.size), "num_kept": int(keep.sum()),
           "keep_fraction": float(keep.mean()) if s.size else 0.0,
           "similarity_mean": float(s.mean()) if s.size else None,
           "similarity_std": float(s.std()) if s.size else None,
           "similarity_min": float(s.min()) if s.size else None,
           "similarity_max": float(s.max()) if s.size else None}
  if per_group is not None:
    stats["groups"] = per_group
  return keep, stats


def resolve_encoder(filter_cfg) -> str:
  """The encoder name `filter.encoder` selects ("auto" resolved)."""
  name = filter_cfg.encoder
  if name == "auto":
    name = "dinov2" if filter_cfg.dinov2_weights else filter_cfg.fallback
  if name not in ENCODERS:
    raise ValueError(f"filter.encoder={filter_cfg.encoder!r} resolves to {name!r}; expected one of {ENCODERS}")
  if name == "dinov2" and not filter_cfg.dinov2_weights:
    raise ValueError("filter.encoder='dinov2' needs filter.dinov2_weights (path to model.safetensors)")
  return name


# ---------------------------------------------------------------------------------------------- encoders


@dataclasses.dataclass
class Encoder:
  """name, and `embed(images uint8 [B, H, W, 3]) -> [B, D]` float32 (jitted)."""
  name: str
  embed: Callable


def pixel_embed(images, grid: int = PIXEL_GRID):
  """uint8 [B, H, W, 3] -> [B, grid*grid*3]: area-downsampled (box means when H, W are multiples of
  grid, else antialiased linear resize), centred and scaled to unit norm per image."""
  x = jnp.asarray(images, jnp.float32) / 255.0
  b, h, w, _ = x.shape
  if h % grid == 0 and w % grid == 0:  # exact area mean over (h/grid x w/grid) boxes
    x = x.reshape(b, grid, h // grid, grid, w // grid, 3).mean(axis=(2, 4))
  else:
    x = jax.image.resize(x, (b, grid, grid, 3), "linear", antialias=True)
  x = x.reshape(b, -1)
  x = x - x.mean(axis=-1, keepdims=True)
  return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


def pixels_encoder() -> Encoder:
  return Encoder("pixels", jax.jit(pixel_embed))


def tokenizer_encoder(world_model, vae_params) -> Encoder:
  """From a `models.world_model.WorldModel` and its tokenizer params: flattened normalised latents."""
  fn = jax.jit(lambda p, x: world_model.encode(p, x).reshape(x.shape[0], -1))
  return Encoder("tokenizer", lambda images: fn(vae_params, jnp.asarray(images)))


def dinov2_encoder(weights_path, image_size: int = 224) -> Encoder:
  model = dinov2_convert.load_model(weights_path, image_size=image_size)
  graphdef, state = nnx.split(model)
  fn = jax.jit(dinov2.embed_fn, static_argnums=0)
  return Encoder("dinov2", lambda images: fn(graphdef, state, jnp.asarray(images)))


def make_encoder(name: str, *, dinov2_weights: str = "", world_model=None, vae_params=None) -> Encoder:
  if name == "pixels":
    return pixels_encoder()
  if name == "tokenizer":
    if world_model is None or vae_params is None:
      raise ValueError("the 'tokenizer' filter encoder needs the trained world model's tokenizer")
    return tokenizer_encoder(world_model, vae_params)
  if name == "dinov2":
    return dinov2_encoder(dinov2_weights)
  raise ValueError(f"unknown filter encoder {name!r}; expected one of {ENCODERS}")


def embed_all(encoder: Encoder, images, batch_size: int) -> np.ndarray:
  """Embeds uint8 images [N, H, W, 3] in batches (the last one padded, so one compilation)."""
  images = np.asarray(images)
  n = len(images)
  out = []
  for i in range(0, n, batch_size):
    chunk = images[i:i + batch_size]
    pad = batch_size - len(chunk)
    if pad:
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
    out.append(np.asarray(encoder.embed(chunk))[:batch_size - pad])
  return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def similarities(encoder: Encoder, terminal, real, batch_size: int) -> np.ndarray:
  """cos(embed(Î_2k), embed(I_m)) [N] for uint8 frames terminal, real [N, H, W, 3]."""
  a = embed_all(encoder, terminal, batch_size)
  b = embed_all(encoder, real, batch_size)
  return np.asarray(cosine_similarity(a, b))


def precision_recall(reject, truly_bad) -> dict:
  """Precision / recall of rejecting truly divergent clips (positives = truly bad). JSON-able."""
  reject = np.asarray(reject, bool)
  bad = np.asarray(truly_bad, bool)
  tp = int(np.sum(reject & bad))
  fp = int(np.sum(reject & ~bad))
  fn = int(np.sum(~reject & bad))
  return {"precision": tp / (tp + fp) if tp + fp else None, "recall": tp / (tp + fn) if tp + fn else None,
          "num_rejected": int(reject.sum()), "num_truly_bad": int(bad.sum()), "tp": tp, "fp": fp, "fn": fn}
