"""Training, saving and loading the KL-VAE tokenizer (models/tokenizer.py).

    summary = train_tokenizer(config, frames, out_dir, log=..., progress=...)   # frames uint8 [N, H, W, 3]
    vae, stats = load_tokenizer(out_dir)

On disk (out_dir):
  checkpoints/          orbax train-state checkpoints (resume)
  params/               EMA VAE parameters (training/params.py)
  tokenizer.json        spec + latent statistics (per-channel shift/scale of the posterior means)
  reconstructions.png   rows: frames | reconstructions
A "pixels" tokenizer (tokenizer.kind, models/tokenizer.py) trains nothing: tokenizer.json only (the
latent statistics are the pixels' per-channel mean and std), no checkpoints/ or params/.
"""

from __future__ import annotations

import pathlib
from typing import Callable

import jax
import numpy as np
from flax import nnx

from wmdagger_jax import video
from wmdagger_jax import workdir
from wmdagger_jax.models.tokenizer import (VAE, LatentStats, TokenizerSpec, latent_stats, round_trip, to_pixels,
                                          to_uint8, vae_loss)
from wmdagger_jax.training import params as params_lib
from wmdagger_jax.training import trainer

META_FILE = "tokenizer.json"


def load_tokenizer(stage_dir) -> tuple[VAE, LatentStats]:
  """(VAE module with the trained EMA weights, LatentStats) from a trained tokenizer's directory."""
  stage_dir = pathlib.Path(stage_dir)
  meta = params_lib.read_meta(stage_dir, META_FILE, "tokenizer")
  spec = TokenizerSpec.from_dict(meta["spec"])
  model = params_lib.abstract_module(lambda: VAE(spec, rngs=nnx.Rngs(0)))  # structure only: no initializer runs
  if model.trainable:
    nnx.update(model, params_lib.load_params(stage_dir / "params", nnx.state(model, nnx.Param)))
  return model, LatentStats.from_dict(meta["latent_stats"])


def encode_frames(model: VAE, frames_u8: np.ndarray, batch: int = 256) -> np.ndarray:
  """Posterior means [N, h, w, C] (un-normalised) of frames uint8 [N, H, W, 3], in batches."""
  return _map_batches(model, lambda vae, x: vae.encode(to_pixels(x))[0], frames_u8, batch)


def round_trip_frames(model: VAE, frames_u8: np.ndarray, batch: int = 256) -> np.ndarray:
  """models/tokenizer.round_trip of frames uint8 [N, H, W, 3] on the host side, in batches (same shape)."""
  return _map_batches(model, round_trip, frames_u8, batch)


def _map_batches(model: VAE, fn, frames_u8: np.ndarray, batch: int) -> np.ndarray:
  """np.concatenate of jit(fn)(model, frames[i:i + batch]) over the frames; the last batch padded to
  `batch` (one compiled shape) when there are more than `batch` frames."""
  graphdef, params = nnx.split(model)
  jfn = jax.jit(lambda p, x: fn(nnx.merge(graphdef, p), x))
  out = []
  for i in range(0, len(frames_u8), batch):
    chunk = np.asarray(frames_u8[i:i + batch])
    n = len(chunk)
    if n < batch and len(frames_u8) > batch:  # keep one compiled shape
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - n, 0)])
    out.append(np.asarray(jfn(params, chunk))[:n])
  return np.concatenate(out)


def train_tokenizer(config, frames: np.ndarray, out_dir, *, log: Callable[[int, dict], None] | None = None,
                    progress=None, mesh=None) -> dict:
  """Trains the VAE on frames uint8 [N, H, W, 3] (config.tokenizer, seed); writes out_dir (module
  docstring) and returns the summary: reconstruction PSNR (dB) of the EMA weights on up to 512
  evenly spaced frames (100 = exact, as for the "pixels" kind), frames, steps, kind, the latent scale
  per channel."""
  cfg = config.tokenizer
  out_dir = pathlib.Path(out_dir)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"tokenizer frames must be uint8 [N, H, W, 3], got {frames.dtype} {frames.shape}")
  spec = TokenizerSpec.from_config(cfg)
  f = spec.downsample
  if frames.shape[1] % f or frames.shape[2] % f:
    raise ValueError(f"frame size {frames.shape[1:3]} is not divisible by tokenizer.downsample={f}")
  model = params_lib.init_module(lambda: VAE(spec, rngs=nnx.Rngs(config.seed)))
  if model.trainable:
    _fit(config, model, frames, out_dir, log=log, progress=progress, mesh=mesh)
  means = encode_frames(model, frames)
  stats = latent_stats(means)
  workdir.write_json(out_dir / META_FILE, {"spec": spec.to_dict(), "latent_stats": stats.to_dict(),
                                           "num_frames": int(len(frames)), "image_size": list(frames.shape[1:3])})
  # Reconstruction quality of the EMA weights (posterior mean), on up to 512 evenly spaced frames.
  idx = np.linspace(0, len(frames) - 1, min(512, len(frames))).astype(int)
  dec = jax.jit(lambda z: to_uint8(model.decode(z)))
  rec = np.concatenate([np.asarray(dec(means[idx][i:i + 128])) for i in range(0, len(idx), 128)])
  err = (rec.astype(np.float64) - frames[idx]) / 255.0
  psnr = float(np.mean(10 * np.log10(1.0 / np.maximum(np.mean(err ** 2, axis=(1, 2, 3)), 1e-10))))
  show = idx[np.linspace(0, len(idx) - 1, min(8, len(idx))).astype(int)]
  video.write_png(out_dir / "reconstructions.png", [frames[show], np.asarray(dec(means[show]))])
  return {"recon_psnr_db": round(psnr, 3), "num_frames": int(len(frames)),
          "steps": int(cfg.steps) if model.trainable else 0, "kind": spec.kind,
          "latent_scale": [round(float(s), 4) for s in stats.scale]}


def _fit(config, model: VAE, frames: np.ndarray, out_dir: pathlib.Path, *, log, progress, mesh) -> None:
  """Trains `model` in place (config.tokenizer): checkpoints/ and params/ in out_dir, the EMA weights in model."""
  cfg = config.tokenizer

  def make_loss(graphdef):
    def loss_fn(p, batch, rng):
      return vae_loss(nnx.merge(graphdef, p), batch["image"], rng, kl_weight=cfg.kl_weight,
                      edge_weight=cfg.edge_weight, recon=cfg.recon)
    return loss_fn

  result = trainer.fit(model, make_loss, trainer.host_batches({"image": frames}, cfg.batch_size, seed=config.seed,
                                                              sampling="draws"),
                       trainer.FitConfig.from_section(cfg, "tokenizer"), rng=jax.random.key(config.seed),
                       checkpoint_dir=out_dir / "checkpoints", params_dir=out_dir / "params", log=log,
                       log_every=config.run.log_every, progress=progress, mesh=mesh)
  nnx.update(model, result.ema_params)
