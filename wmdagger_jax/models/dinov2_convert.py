"""Converts a DINOv2 `model.safetensors` file to `models.dinov2.Dinov2`, and torch's bicubic kernel in numpy.

Key layouts accepted (docs/data_formats.md#dinov2-weights):
  - Hugging Face (`facebook/dinov2-small`, `facebook/dinov2-with-registers-small`): `embeddings.*`,
    `encoder.layer.{i}.attention.attention.{query,key,value}`, `layer_scale{1,2}.lambda1`, `layernorm.*`
    (an optional `dinov2.` / `dinov2_with_registers.` prefix is stripped);
  - the original torch-hub layout saved as safetensors: `cls_token`, `pos_embed`, `patch_embed.proj`,
    `blocks.{i}.attn.qkv` (fused q, k, v), `attn.proj`, `ls{1,2}.gamma`, `norm.*`. (A hub `.pth` pickle
    needs torch to read; save its state_dict with `safetensors.torch.save_file` first.)
Linear weights are transposed ((out, in) -> (in, out)), the patch conv (O, I, kh, kw) -> (kh, kw, I, O).
The number of heads is not stored in the file: it is hidden_size // 64 (true for every DINOv2 size).

Position embeddings are resized from the checkpoint's grid (37x37 at 518 px) to the target grid with
torch's `F.interpolate(mode="bicubic", align_corners=False)`: a = -0.75 without antialias (what
transformers' `Dinov2Model` does at run time) and, with antialias (what `Dinov2WithRegistersModel`
does), torch's separable anti-aliased filter, whose cubic uses a = -0.5. `jax.image.resize("cubic")`
(a = -0.5, no antialias) differs from both, hence this numpy port (tested against torch).
"""

from __future__ import annotations

import math
import os
import re

import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax.models import dinov2 as dinov2_lib

# ----------------------------------------------------------------------------------------------------
# torch's bicubic interpolation (aten/src/ATen/native/UpSample.h, cpu/UpSampleKernel.cpp), in numpy


def _cubic1(x, a):  # |x| <= 1
  return ((a + 2) * x - (a + 3)) * x * x + 1


def _cubic2(x, a):  # 1 < |x| < 2
  return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a


def _bicubic_matrix(n_in: int, n_out: int) -> np.ndarray:
  """[n_out, n_in] weights of torch's upsample_bicubic2d along one axis (align_corners=False, a=-0.75)."""
  a, scale = -0.75, n_in / n_out
  w = np.zeros((n_out, n_in), np.float64)
  for i in range(n_out):
    src = scale * (i + 0.5) - 0.5  # not clamped for cubic
    x0 = math.floor(src)
    t = src - x0
    coeffs = (_cubic2(t + 1, a), _cubic1(t, a), _cubic1(1 - t, a), _cubic2(2 - t, a))
    for off, c in zip((-1, 0, 1, 2), coeffs):
      w[i, min(max(x0 + off, 0), n_in - 1)] += c  # indices clamped to the border
  return w


def _aa_cubic(x):  # torch's antialias filter: Keys' cubic with a = -0.5 (as Pillow)
  a = -0.5
  x = abs(x)
  if x < 1:
    return ((a + 2) * x - (a + 3)) * x * x + 1
  if x < 2:
    return (((x - 5) * x + 8) * x - 4) * a
  return 0.0


def _bicubic_aa_matrix(n_in: int, n_out: int) -> np.ndarray:
  """[n_out, n_in] weights of torch's _upsample_bicubic2d_aa along one axis (align_corners=False)."""
  scale = n_in / n_out
  support = 2.0 * scale if scale >= 1.0 else 2.0
  invscale = 1.0 / scale if scale >= 1.0 else 1.0
  w = np.zeros((n_out, n_in), np.float64)
  for i in range(n_out):
    center = scale * (i + 0.5)
    xmin = max(int(center - support + 0.5), 0)
    xmax = min(int(center + support + 0.5), n_in)
    ws = np.array([_aa_cubic((j - center + 0.5) * invscale) for j in range(xmin, xmax)])
    if ws.sum() != 0:
      ws = ws / ws.sum()
    w[i, xmin:xmax] = ws
  return w


def torch_bicubic_resize(x: np.ndarray, out_hw: tuple[int, int], *, antialias: bool = False) -> np.ndarray:
  """torch.nn.functional.interpolate(x, size=out_hw, mode="bicubic", align_corners=False,
  antialias=antialias) for x [H, W, C] (channels last), computed in float64, returned as x.dtype."""
  h, w = x.shape[:2]
  make = _bicubic_aa_matrix if antialias else _bicubic_matrix
  wh, ww = make(h, out_hw[0]), make(w, out_hw[1])
  out = np.einsum("oh,hwc->owc", wh, x.astype(np.float64))
  out = np.einsum("pw,owc->opc", ww, out)
  return out.astype(x.dtype)


def resize_pos_embed(pos: np.ndarray, grid: int, *, antialias: bool) -> np.ndarray:
  """[1, 1 + G*G, D] -> [1, 1 + grid*grid, D]: the cls position kept, the G x G grid resized."""
  n = pos.shape[1] - 1
  g = int(round(math.sqrt(n)))
  if g * g != n:
    raise ValueError(f"position embeddings have {n} patch positions, not a square grid")
  if g == grid:
    return pos
  patches = torch_bicubic_resize(pos[0, 1:].reshape(g, g, -1), (grid, grid), antialias=antialias)
  return np.concatenate([pos[:, :1], patches.reshape(1, grid * grid, -1)], axis=1)


# ----------------------------------------------------------------------------------------------------
# Checkpoint reading


def read_safetensors(path) -> dict[str, np.ndarray]:
  path = os.fspath(path)
  if not os.path.exists(path):
    raise FileNotFoundError(f"DINOv2 weights file {path!r} does not exist (filter.dinov2_weights); download "
                            f"facebook/dinov2-small's model.safetensors and pass its path")
  if os.path.isdir(path):
    path = os.path.join(path, "model.safetensors")
    if not os.path.exists(path):
      raise FileNotFoundError(f"no model.safetensors in the directory {os.path.dirname(path)!r}")
  from safetensors import SafetensorError
  from safetensors.numpy import load_file
  try:
    return load_file(path)
  except (SafetensorError, OSError, ValueError) as e:
    raise ValueError(f"{path!r} is not a readable safetensors file ({e}); a torch .pth checkpoint must "
                     f"be saved with safetensors.torch.save_file first") from None


def _canonical(raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
  """Maps either layout to HF names with per-layer q/k/v split."""
  sd = {re.sub(r"^(dinov2_with_registers|dinov2)\.", "", k): v for k, v in raw.items()}
  if "embeddings.cls_token" in sd:
    return sd
  if "cls_token" not in sd:
    raise ValueError("not a DINOv2 checkpoint: neither 'embeddings.cls_token' (Hugging Face layout) nor "
                     f"'cls_token' (torch-hub layout) is in it; first keys: {sorted(sd)[:5]}")
  out = {"embeddings.cls_token": sd["cls_token"]}
  hub = {"pos_embed": "embeddings.position_embeddings", "register_tokens": "embeddings.register_tokens",
         "mask_token": "embeddings.mask_token", "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
         "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias", "norm.weight": "layernorm.weight",
         "norm.bias": "layernorm.bias"}
  out.update({new: sd[old] for old, new in hub.items() if old in sd})
  for k, v in sd.items():
    m = re.match(r"blocks\.(\d+)\.(.+)$", k)
    if not m:
      continue
    p, rest = f"encoder.layer.{m.group(1)}.", m.group(2)
    if rest.startswith("attn.qkv."):
      kind = rest.rsplit(".", 1)[1]
      for name, part in zip(("query", "key", "value"), np.split(v, 3, axis=0)):
        out[f"{p}attention.attention.{name}.{kind}"] = part
      continue
    rest = (rest.replace("attn.proj.", "attention.output.dense.").replace("ls1.gamma", "layer_scale1.lambda1")
            .replace("ls2.gamma", "layer_scale2.lambda1"))
    out[p + rest] = v
  return out


def config_from_checkpoint(sd: dict[str, np.ndarray], image_size: int) -> dinov2_lib.Dinov2Config:
  d = sd["embeddings.cls_token"].shape[-1]
  layers = sorted({int(m.group(1)) for k in sd if (m := re.match(r"encoder\.layer\.(\d+)\.", k))})
  if not layers or layers != list(range(len(layers))):
    raise ValueError(f"checkpoint layers must be numbered 0..L-1, found {layers[:5]}...")
  proj = _get(sd, "embeddings.patch_embeddings.projection.weight", None)
  fc1 = _get(sd, "encoder.layer.0.mlp.fc1.weight", None)
  if proj.ndim != 4 or proj.shape[2] != proj.shape[3]:
    raise ValueError(f"embeddings.patch_embeddings.projection.weight has shape {proj.shape}, expected (D, 3, p, p)")
  regs = sd.get("embeddings.register_tokens")
  return dinov2_lib.Dinov2Config(hidden_size=d, num_layers=len(layers), num_heads=max(d // 64, 1),
                                 mlp_ratio=fc1.shape[0] / d, patch_size=proj.shape[-1], image_size=image_size,
                                 num_registers=0 if regs is None else regs.shape[1])


def _get(sd, key, shape):
  if key not in sd:
    raise ValueError(f"DINOv2 checkpoint is missing the key {key!r}")
  v = sd[key]
  if shape is not None and tuple(v.shape) != tuple(shape):
    raise ValueError(f"DINOv2 checkpoint key {key!r} has shape {tuple(v.shape)}, expected {tuple(shape)}")
  return np.asarray(v, np.float32)


def convert(raw: dict[str, np.ndarray], *, image_size: int = 224, register_variant: bool | None = None):
  """(Dinov2Config, {module path: array}) from a checkpoint dict; shapes checked key by key."""
  sd = _canonical(raw)
  cfg = config_from_checkpoint(sd, image_size)
  if image_size % cfg.patch_size:
    raise ValueError(f"image_size={image_size} must be a multiple of the patch size {cfg.patch_size}")
  d, f, p = cfg.hidden_size, cfg.mlp_size, cfg.patch_size
  antialias = cfg.num_registers > 0 if register_variant is None else register_variant
  pos = _get(sd, "embeddings.position_embeddings", None)
  if pos.ndim != 3 or pos.shape[0] != 1 or pos.shape[2] != d:
    raise ValueError(f"DINOv2 checkpoint key 'embeddings.position_embeddings' has shape {pos.shape}, "
                     f"expected (1, 1 + G*G, {d})")
  e = "embeddings."
  out = {
      ("cls_token",): _get(sd, e + "cls_token", (1, 1, d)),
      ("pos_embed",): resize_pos_embed(pos, cfg.grid, antialias=antialias),
      ("register_tokens",): (_get(sd, e + "register_tokens", (1, cfg.num_registers, d)) if cfg.num_registers
                             else np.zeros((1, 0, d), np.float32)),
      ("patch_embed", "kernel"): _get(sd, e + "patch_embeddings.projection.weight", (d, 3, p, p)).transpose(2, 3, 1, 0),
      ("patch_embed", "bias"): _get(sd, e + "patch_embeddings.projection.bias", (d,)),
      ("norm", "scale"): _get(sd, "layernorm.weight", (d,)),
      ("norm", "bias"): _get(sd, "layernorm.bias", (d,)),
  }
  lin = {"attn.query": ("attention.attention.query", d, d), "attn.key": ("attention.attention.key", d, d),
         "attn.value": ("attention.attention.value", d, d), "attn.out": ("attention.output.dense", d, d),
         "fc1": ("mlp.fc1", d, f), "fc2": ("mlp.fc2", f, d)}
  for i in range(cfg.num_layers):
    pre = f"encoder.layer.{i}."
    blk = ("blocks", i)
    for ours, (theirs, din, dout) in lin.items():
      path = blk + tuple(ours.split("."))
      out[path + ("kernel",)] = _get(sd, f"{pre}{theirs}.weight", (dout, din)).T
      out[path + ("bias",)] = _get(sd, f"{pre}{theirs}.bias", (dout,))
    for n in (1, 2):
      out[blk + (f"norm{n}", "scale")] = _get(sd, f"{pre}norm{n}.weight", (d,))
      out[blk + (f"norm{n}", "bias")] = _get(sd, f"{pre}norm{n}.bias", (d,))
      out[blk + (f"ls{n}",)] = _get(sd, f"{pre}layer_scale{n}.lambda1", (d,))
  return cfg, out


def load_model(path, *, image_size: int = 224, register_variant: bool | None = None) -> dinov2_lib.Dinov2:
  """Reads `path` (a model.safetensors file or a directory holding one) into a Dinov2 module.
  ValueError naming the file and the key when a weight is NaN/inf (it would make every similarity of
  the filter NaN)."""
  raw = read_safetensors(path)
  for key, v in raw.items():
    v = np.asarray(v)
    if np.issubdtype(v.dtype, np.floating) and not np.isfinite(v).all():
      raise ValueError(f"{os.fspath(path)!r}: DINOv2 weight {key!r} holds {int((~np.isfinite(v)).sum())} non-finite "
                       f"values (NaN/inf) of {v.size}: the weights file is damaged; download it again")
  cfg, params = convert(raw, image_size=image_size, register_variant=register_variant)
  model = nnx.eval_shape(lambda: dinov2_lib.Dinov2(cfg, rngs=nnx.Rngs(0)))
  state = nnx.state(model, nnx.Param)
  flat = dict(nnx.to_flat_state(state))
  missing = sorted(set(flat) - set(params))
  if missing:
    raise ValueError(f"converter produced no value for the module parameters {missing[:5]}")
  for path_, var in flat.items():
    value = params[path_]
    if tuple(var.get_value().shape) != value.shape:
      raise ValueError(f"parameter {'.'.join(map(str, path_))}: converted shape {value.shape} "
                       f"!= module shape {tuple(var.get_value().shape)}")
    var.set_value(jnp.asarray(value))
  nnx.update(model, state)
  return model
