"""Stage `tokenizer`: trains the KL-VAE on every frame of the task demos and play data.

Inputs:  collect/demos/ and collect/play/ (RLDS datasets, `data.rlds.read_episodes`).
Outputs (out_dir):
  checkpoints/          orbax train-state checkpoints (resume)
  params/               EMA VAE parameters (orbax StandardCheckpointer, an nnx.State pytree)
  tokenizer.json        spec + latent statistics (per-channel shift/scale of the posterior means)
  reconstructions.png   rows: frames | reconstructions
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import parallel, pipeline
from wmdagger_jax.models.tokenizer import VAE, LatentStats, TokenizerSpec, latent_stats, to_pixels, to_uint8, vae_loss
from wmdagger_jax.training import checkpoint as ckpt_lib
from wmdagger_jax.training.loop import train_loop
from wmdagger_jax.training.state import create_train_state, make_optimizer
from wmdagger_jax.training.steps import make_train_step


def load_collect_episodes(collect_dir, *, include_play: bool = True) -> list[dict]:
  """Task demos (collect/demos) and, if include_play, play data (collect/play) as in-memory episodes."""
  from wmdagger_jax.data import rlds  # lazy: tfds is not needed to run models/benchmarks
  collect_dir = pathlib.Path(collect_dir)
  parts = ["demos"] + (["play"] if include_play else [])
  episodes = []
  for part in parts:
    d = collect_dir / part
    if not d.exists():
      if part == "demos":
        raise FileNotFoundError(f"{d} does not exist: the collect stage writes the task demos there")
      continue
    episodes += rlds.read_episodes(str(d))
  if not episodes:
    raise ValueError(f"no episodes found in {collect_dir} ({', '.join(parts)})")
  return episodes


def frame_sampler(num_frames: int, batch_size: int, seed: int):
  """Deterministic batch indices: indices(step) depends only on (seed, step), so resume replays the
  same data order."""
  def indices(step: int) -> np.ndarray:
    return np.random.default_rng([seed, step]).integers(0, num_frames, batch_size)
  return indices


def _local_rows(rows: np.ndarray) -> np.ndarray:
  """This process's share of a global batch of indices (all of it on one process)."""
  n = jax.process_count()
  return rows.reshape(n, -1)[jax.process_index()] if n > 1 else rows


def save_params(path, params) -> None:
  import orbax.checkpoint as ocp
  path = pathlib.Path(path).absolute()
  with ocp.StandardCheckpointer() as ck:
    ck.save(path, params, force=True)


def load_params(path, params_like):
  """Restores a params pytree saved by save_params onto the structure (and shardings) of params_like."""
  import orbax.checkpoint as ocp
  path = pathlib.Path(path).absolute()
  if not path.exists():
    raise FileNotFoundError(f"no parameters at {path}")
  with ocp.StandardCheckpointer() as ck:
    return ck.restore(path, ckpt_lib.abstract_like(params_like))


def init_module(ctor):
  """`ctor()` (an nnx.Module built with its rngs) initialised in ONE jitted program.

  Built eagerly, every parameter shape's initializer (truncated normal: erfinv) is a separate XLA
  compile: 11 of them for the tiny VAE, 11-14 CPU-s (65 s wall on the loaded 2-core machine) before
  the first train step. One program compiled at XLA's optimisation level 0 on CPU (its run time is
  negligible) costs ~3 CPU-s and gives the same values (same keys, same ops)."""
  graphdef, _ = nnx.split(nnx.eval_shape(ctor))
  options = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else None
  on = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])  # where eager init puts it (multi-host too)
  state = jax.jit(lambda: nnx.split(ctor())[1], out_shardings=on, compiler_options=options)()
  return nnx.merge(graphdef, state)


def load_tokenizer(stage_dir):
  """(VAE module with the trained EMA weights, LatentStats) from a completed tokenizer stage dir."""
  stage_dir = pathlib.Path(stage_dir)
  meta_path = stage_dir / "tokenizer.json"
  if not meta_path.exists():
    raise FileNotFoundError(f"{meta_path} does not exist: run the tokenizer stage first")
  meta = json.loads(meta_path.read_text())
  spec = TokenizerSpec(**meta["spec"])
  model = nnx.eval_shape(lambda: VAE(spec, rngs=nnx.Rngs(0)))  # structure only: no initializer runs
  params = load_params(stage_dir / "params", nnx.state(model, nnx.Param))
  nnx.update(model, params)
  return model, LatentStats.from_dict(meta["latent_stats"])


def encode_frames(model: VAE, frames_u8: np.ndarray, batch: int = 256) -> np.ndarray:
  """Posterior means [N, h, w, C] (un-normalised) of frames uint8 [N, H, W, 3], in batches."""
  graphdef, params = nnx.split(model)
  fn = jax.jit(lambda p, x: nnx.merge(graphdef, p).encode(to_pixels(x))[0])
  out = []
  for i in range(0, len(frames_u8), batch):
    chunk = frames_u8[i:i + batch]
    n = len(chunk)
    if n < batch and len(frames_u8) > batch:  # keep one compiled shape
      chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - n, 0)])
    out.append(np.asarray(fn(params, chunk))[:n])
  return np.concatenate(out)


def write_png(path, rows: list[np.ndarray]) -> None:
  """rows: list of uint8 [N, H, W, 3] of equal shape -> one grid PNG (a row per entry)."""
  import cv2
  grid = np.concatenate([np.concatenate(list(r), axis=1) for r in rows], axis=0)
  pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
  cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))


def train_tokenizer(config, frames: np.ndarray, out_dir, *, log=None, progress=None, mesh=None) -> dict:
  """Trains the VAE on frames uint8 [N, H, W, 3]; writes out_dir/{checkpoints, params, tokenizer.json}."""
  cfg = config.tokenizer
  out_dir = pathlib.Path(out_dir)
  if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
    raise ValueError(f"tokenizer frames must be uint8 [N, H, W, 3], got {frames.dtype} {frames.shape}")
  f = cfg.downsample
  if frames.shape[1] % f or frames.shape[2] % f:
    raise ValueError(f"frame size {frames.shape[1:3]} is not divisible by tokenizer.downsample={f}")
  mesh = mesh or parallel.make_mesh()
  parallel.check_divisible(cfg.batch_size, mesh, "tokenizer.batch_size")
  spec = TokenizerSpec.from_config(cfg)
  model = init_module(lambda: VAE(spec, rngs=nnx.Rngs(config.seed)))
  graphdef, params = nnx.split(model, nnx.Param)
  optimizer, schedule = make_optimizer(cfg.learning_rate, cfg.steps, cfg.warmup_steps, cfg.weight_decay, 1.0)
  state = jax.device_put(create_train_state(params, optimizer), parallel.replicated(mesh))

  def loss_fn(p, batch, rng):
    return vae_loss(nnx.merge(graphdef, p), batch, rng, kl_weight=cfg.kl_weight, edge_weight=cfg.edge_weight,
                    recon=cfg.recon)

  step_fn = make_train_step(loss_fn, optimizer, ema_decay=cfg.ema_decay, ema_bias_correction=cfg.ema_bias_correction,
                            schedule=schedule, state_sharding=parallel.replicated(mesh))
  sampler = frame_sampler(len(frames), cfg.batch_size, config.seed)
  ckpt = ckpt_lib.Checkpointer(out_dir / "checkpoints")
  try:
    state = train_loop(state=state, train_step=step_fn,
                       get_batch=lambda s: parallel.shard_batch(frames[_local_rows(sampler(s))], mesh),
                       num_steps=cfg.steps, rng=jax.random.key(config.seed), checkpointer=ckpt,
                       checkpoint_every=cfg.checkpoint_every,
                       log=(lambda s, m: log("tokenizer", s, m)) if log else None,
                       log_every=config.run.log_every, progress=progress)
  finally:
    ckpt.close()
  ema = jax.device_get(state.ema_params)
  nnx.update(model, ema)
  means = encode_frames(model, frames)
  stats = latent_stats(means)
  save_params(out_dir / "params", ema)
  meta = {"spec": {"downsample": spec.downsample, "latent_channels": spec.latent_channels,
                   "base_channels": spec.base_channels, "dtype": spec.dtype},
          "latent_stats": stats.to_dict(), "num_frames": int(len(frames)), "image_size": list(frames.shape[1:3])}
  pipeline.write_json_atomic(out_dir / "tokenizer.json", meta)
  # Reconstruction quality of the EMA weights (posterior mean), on up to 512 evenly spaced frames.
  idx = np.linspace(0, len(frames) - 1, min(512, len(frames))).astype(int)
  dec = jax.jit(lambda z: to_uint8(model.decode(z)))
  rec = np.concatenate([np.asarray(dec(means[idx][i:i + 128])) for i in range(0, len(idx), 128)])
  err = (rec.astype(np.float64) - frames[idx]) / 255.0
  psnr = float(np.mean(10 * np.log10(1.0 / np.maximum(np.mean(err ** 2, axis=(1, 2, 3)), 1e-10))))
  show = idx[np.linspace(0, len(idx) - 1, min(8, len(idx))).astype(int)]
  write_png(out_dir / "reconstructions.png", [frames[show], np.asarray(dec(means[show]))])
  return {"recon_psnr_db": round(psnr, 3), "num_frames": int(len(frames)), "steps": int(cfg.steps),
          "latent_scale": [round(float(s), 4) for s in stats.scale]}


@pipeline.stage("tokenizer", sections=("seed", "sim", "data", "tokenizer"), deps=("collect",))
def run(ctx) -> dict:
  episodes = load_collect_episodes(ctx.input_dir("collect"), include_play=True)
  frames = np.concatenate([np.asarray(ep["image"]) for ep in episodes])
  return train_tokenizer(ctx.config, frames, ctx.out_dir, log=ctx.log.write, progress=ctx.progress)
