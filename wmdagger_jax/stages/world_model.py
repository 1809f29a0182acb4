"""Stage `world_model`: trains EAC-WM's video DiT on latent windows of demos (+ play data).

Inputs: collect/ (episodes), tokenizer/ (VAE weights + latent stats).
Outputs (out_dir):
  checkpoints/       orbax train-state checkpoints (resume at the same step, same data order)
  params/            EMA DiT parameters
  world_model.json   spec, cond_scale, camera, hand_eye, tokenizer dir, training summary
  samples/step_*.png rows per clip: context | generated | ground truth (EMA weights)

Loading for synthesis (batched rollout):
  wm, params, camera, hand_eye = load_world_model(workdir / "world_model", workdir / "tokenizer")
  frames = wm.rollout(params, context [B,p,H,W,3] uint8, actions [B,p+L,8], camera, hand_eye, rng)
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import geometry, parallel, pipeline
from wmdagger_jax.models.dit import DiTSpec, VideoDiT
from wmdagger_jax.models.tokenizer import TokenizerSpec
from wmdagger_jax.models.world_model import (WorldModel, WorldModelSpec, condition_scale, flow_training_loss,
                                             frame_actions, window_psnr_ssim)
from wmdagger_jax.stages.tokenizer import (encode_frames, init_module, load_collect_episodes, load_params,
                                           load_tokenizer, save_params, write_png)
from wmdagger_jax.training import checkpoint as ckpt_lib
from wmdagger_jax.training.loop import train_loop
from wmdagger_jax.training.state import create_train_state, make_optimizer
from wmdagger_jax.training.steps import make_train_step


def shared_camera(episodes):
  """The (Camera, hand_eye [4,4]) all episodes share; ValueError naming the first that differs."""
  cam0, he0 = episodes[0]["camera"], np.asarray(episodes[0]["hand_eye"], np.float32)
  for i, ep in enumerate(episodes[1:], 1):
    if ep["camera"] != cam0 or not np.allclose(np.asarray(ep["hand_eye"]), he0, atol=1e-6):
      raise ValueError(f"episode {i} has another camera/hand_eye than episode 0; the world model assumes one "
                       f"camera per dataset")
  return geometry.camera_from_dict(cam0), he0


@dataclasses.dataclass
class LatentWindows:
  """Windows as indices into a flat latent array: latents [M, h, w, C] (normalised), grid [N, T] int,
  actions [N, T, 8], images [M, H, W, 3] uint8 (for ground truth), episode [N]."""
  latents: np.ndarray
  grid: np.ndarray
  actions: np.ndarray
  images: np.ndarray
  episode: np.ndarray


def build_windows(episodes, latents_flat, p: int, q: int, condition_source: str = "pose") -> LatentWindows:
  """Windows of p + q frames; `actions` are the per-frame condition vectors of `condition_source`
  (models/world_model.py `frame_actions`)."""
  from wmdagger_jax.data import windows as wlib
  w = wlib.wm_windows(episodes, p, q, lazy_images=True, short="skip")
  images = w["images"]
  acts = frame_actions(w["poses"], w["gripper"], w["actions"], condition_source)
  return LatentWindows(latents_flat, images.grid, acts, images.flat, np.asarray(w["episode"]))


def window_sampler(num_windows: int, batch_size: int, seed: int):
  def indices(step: int) -> np.ndarray:
    return np.random.default_rng([seed, 1, step]).integers(0, num_windows, batch_size)
  return indices


def local_rows(rows: np.ndarray) -> np.ndarray:
  """This process's share of a global batch of row indices (all of it on one process)."""
  n = jax.process_count()
  return rows.reshape(n, -1)[jax.process_index()] if n > 1 else rows


def make_loss_fn(wm: WorldModel, graphdef, camera, hand_eye, cfg):
  def loss_fn(params, batch, rng):
    cond = wm.scaled_conditions(batch["actions"], camera, hand_eye)
    return flow_training_loss(nnx.merge(graphdef, params), batch["latents"], cond, rng,
                              context_frames=wm.spec.context_frames, timestep_sampling=cfg.timestep_sampling,
                              logit_mean=cfg.logit_mean, logit_std=cfg.logit_std, loss_weighting=cfg.loss_weighting)
  return loss_fn


def evaluate_condition(wm: WorldModel, params, win: LatentWindows, rows: np.ndarray, camera, hand_eye, rng, *,
                       num_steps: int, sampler: str, batch: int = 32) -> dict:
  """PSNR/SSIM against the ground truth of predictions for windows `rows` with
    true      their own actions,
    shuffled  the actions of the window half the list away (another motion, relative to its own anchor),
    zero      every frame's vector = the anchor's, the last context frame's (no motion),
  plus two references without the DiT: copy_last (every target frame = the last context frame) and
  recon (the tokenizer's reconstruction of the true target frames: the ceiling)."""
  p = wm.spec.context_frames
  acts = win.actions[rows]
  shuffled = acts[np.roll(np.arange(len(rows)), max(1, len(rows) // 2))]
  zero = np.repeat(acts[:, p - 1:p], acts.shape[1], axis=1)
  truth = win.images[win.grid[rows, p:]]
  ctx = win.images[win.grid[rows, :p]]
  out = {}
  for name, a in (("true", acts), ("shuffled", shuffled), ("zero", zero)):
    preds = []
    for i in range(0, len(rows), batch):
      preds.append(np.asarray(wm.predict(params, ctx[i:i + batch], a[i:i + batch], camera, hand_eye,
                                         jax.random.fold_in(rng, i), num_steps=num_steps, sampler=sampler)))
    out[f"psnr_{name}"], out[f"ssim_{name}"] = window_psnr_ssim(np.concatenate(preds), truth)
  copy = np.repeat(ctx[:, -1:], truth.shape[1], axis=1)
  out["psnr_copy_last"], out["ssim_copy_last"] = window_psnr_ssim(copy, truth)
  out["psnr_recon"], out["ssim_recon"] = window_psnr_ssim(reconstruct(wm, params, truth, batch), truth)
  return out


def reconstruct(wm: WorldModel, params, frames, batch: int) -> np.ndarray:
  """The tokenizer's reconstruction decode(encode(x)) of uint8 frames [N, ...] (same shape), `batch`
  leading rows per call: the ceiling any world-model prediction in this latent space can reach."""
  fn = jax.jit(lambda x: wm.decode(params["tokenizer"], wm.encode(params["tokenizer"], x)))
  return np.concatenate([np.asarray(fn(frames[i:i + batch])) for i in range(0, len(frames), batch)])


def save_samples(path, wm, params, win, rows, camera, hand_eye, rng, num_steps, sampler):
  p = wm.spec.context_frames
  ctx = win.images[win.grid[rows, :p]]
  gen = np.asarray(wm.predict(params, ctx, win.actions[rows], camera, hand_eye, rng, num_steps=num_steps,
                              sampler=sampler))
  truth = win.images[win.grid[rows, p:]]
  blank = np.zeros_like(ctx)
  top = np.concatenate([ctx, gen], axis=1)        # context | generated
  bottom = np.concatenate([blank, truth], axis=1)  # (blank) | ground truth
  write_png(path, [r for pair in zip(top, bottom) for r in pair])


def train_world_model(config, episodes, tokenizer_dir, out_dir, *, log=None, progress=None, mesh=None) -> dict:
  cfg, p, q = config.world_model, config.data.context_frames, config.data.future_frames
  out_dir, tokenizer_dir = pathlib.Path(out_dir), pathlib.Path(tokenizer_dir)
  mesh = mesh or parallel.make_mesh()
  parallel.check_divisible(cfg.batch_size, mesh, "world_model.batch_size")
  camera, hand_eye = shared_camera(episodes)
  image_size = tuple(np.asarray(episodes[0]["image"]).shape[1:3])
  vae, stats = load_tokenizer(tokenizer_dir)
  spec = WorldModelSpec.from_config(config, image_size=image_size)
  if spec.tokenizer != vae.spec:
    raise ValueError(f"the tokenizer in {tokenizer_dir} was trained with {vae.spec}, the config asks for "
                     f"{spec.tokenizer}")
  frames = np.concatenate([np.asarray(ep["image"]) for ep in episodes])
  latents = np.asarray(stats.normalize(jnp.asarray(encode_frames(vae, frames))), np.float32)
  win = build_windows(episodes, latents, p, q, spec.condition_source)
  # Hold out the windows of the last episode for sample videos / the condition check (when > 1 episode).
  held = win.episode == win.episode.max() if len(episodes) > 1 else np.zeros(len(win.episode), bool)
  train_rows, held_rows = np.flatnonzero(~held), np.flatnonzero(held)
  if len(held_rows) == 0:
    held_rows = train_rows
  cond_scale = condition_scale(spec, win.actions[train_rows[:: max(1, len(train_rows) // 512)]], camera, hand_eye)
  wm = WorldModel(spec, stats, cond_scale)
  dit = init_module(lambda: VideoDiT(spec.dit, rngs=nnx.Rngs(config.seed)))  # one compile, same values
  graphdef, params = nnx.split(dit, nnx.Param)
  optimizer, schedule = make_optimizer(cfg.learning_rate, cfg.steps, cfg.warmup_steps, cfg.weight_decay, cfg.grad_clip)
  rep = parallel.replicated(mesh)
  state = jax.device_put(create_train_state(params, optimizer), rep)
  step_fn = make_train_step(make_loss_fn(wm, graphdef, camera, jnp.asarray(hand_eye), cfg), optimizer,
                            ema_decay=cfg.ema_decay, ema_bias_correction=cfg.ema_bias_correction, schedule=schedule,
                            state_sharding=rep)
  sampler = window_sampler(len(train_rows), cfg.batch_size, config.seed)

  def get_batch(step):
    rows = local_rows(train_rows[sampler(step)])
    return parallel.shard_batch({"latents": win.latents[win.grid[rows]], "actions": win.actions[rows]}, mesh)

  vae_params = jax.device_put(nnx.state(vae, nnx.Param), rep)
  show = held_rows[np.linspace(0, len(held_rows) - 1, min(4, len(held_rows))).astype(int)]

  def sample_hook(step, st):
    if parallel.is_main_process():
      save_samples(out_dir / "samples" / f"step_{step:07d}.png", wm, {"tokenizer": vae_params, "dit": st.ema_params},
                   win, show, camera, hand_eye, jax.random.key(step), cfg.sample_steps, cfg.sampler)

  meta = {"spec": _spec_dict(spec), "cond_scale": cond_scale.tolist(), "latent_stats": stats.to_dict()}
  ckpt = ckpt_lib.Checkpointer(out_dir / "checkpoints")
  try:
    state = train_loop(state=state, train_step=step_fn, get_batch=get_batch, num_steps=cfg.steps,
                       rng=jax.random.key(config.seed + 1), checkpointer=ckpt, checkpoint_every=cfg.checkpoint_every,
                       log=(lambda s, m: log("world_model", s, m)) if log else None, log_every=config.run.log_every,
                       hooks=[(cfg.sample_every, sample_hook)], progress=progress, meta=meta)
  finally:
    ckpt.close()
  ema = jax.device_get(state.ema_params)
  save_params(out_dir / "params", ema)
  params_all = {"tokenizer": vae_params, "dit": ema}
  sample_hook(cfg.steps, state)
  eval_rows = held_rows[np.linspace(0, len(held_rows) - 1, min(64, len(held_rows))).astype(int)]
  gap = evaluate_condition(wm, params_all, win, eval_rows, camera, hand_eye, jax.random.key(7),
                           num_steps=cfg.sample_steps, sampler=cfg.sampler)
  summary = {"num_windows": int(len(train_rows)), "held_out_windows": int(len(held_rows)),
             **{k: round(v, 4) for k, v in gap.items()}}
  pipeline.write_json_atomic(out_dir / "world_model.json", {
      **meta, "camera": geometry.camera_to_dict(camera), "hand_eye": np.asarray(hand_eye).tolist(),
      "tokenizer_dir": str(tokenizer_dir.name), "summary": summary})
  return summary


def _spec_dict(spec: WorldModelSpec) -> dict:
  d = dataclasses.asdict(spec)
  d["image_size"] = list(spec.image_size)
  d["dit"]["latent_hw"] = list(spec.dit.latent_hw)
  return d


def spec_from_dict(d: dict) -> WorldModelSpec:
  d = dict(d)
  tok = TokenizerSpec(**d.pop("tokenizer"))
  dd = dict(d.pop("dit"))
  dd["latent_hw"] = tuple(dd["latent_hw"])
  d.setdefault("condition_source", "action")  # world models saved before the key existed paired action[i]
  return WorldModelSpec(tokenizer=tok, dit=DiTSpec(**dd), image_size=tuple(d.pop("image_size")), **d)


def load_world_model(stage_dir, tokenizer_dir):
  """(WorldModel, params {"tokenizer", "dit"}, Camera, hand_eye [4,4]) from completed stage dirs."""
  stage_dir = pathlib.Path(stage_dir)
  meta_path = stage_dir / "world_model.json"
  if not meta_path.exists():
    raise FileNotFoundError(f"{meta_path} does not exist: run the world_model stage first")
  meta = json.loads(meta_path.read_text())
  spec = spec_from_dict(meta["spec"])
  from wmdagger_jax.models.tokenizer import LatentStats
  wm = WorldModel(spec, LatentStats.from_dict(meta["latent_stats"]), np.asarray(meta["cond_scale"], np.float32))
  vae, _ = load_tokenizer(tokenizer_dir)
  dit_like = nnx.state(nnx.eval_shape(lambda: VideoDiT(spec.dit, rngs=nnx.Rngs(0))), nnx.Param)  # structure only
  params = {"tokenizer": nnx.state(vae, nnx.Param), "dit": load_params(stage_dir / "params", dit_like)}
  return wm, params, geometry.camera_from_dict(meta["camera"]), np.asarray(meta["hand_eye"], np.float32)


@pipeline.stage("world_model", sections=("seed", "sim", "data", "tokenizer", "world_model"),
                deps=("collect", "tokenizer"))
def run(ctx) -> dict:
  episodes = load_collect_episodes(ctx.input_dir("collect"), include_play=ctx.config.world_model.use_play_data)
  return train_world_model(ctx.config, episodes, ctx.input_dir("tokenizer"), ctx.out_dir, log=ctx.log.write,
                           progress=ctx.progress)
