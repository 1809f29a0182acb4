"""Training, saving and loading EAC-WM's video DiT (models/world_model.py) on latent windows of
episodes, with the held-out checks of its conditioning.

    summary = train_world_model(config, episodes, tokenizer_dir, out_dir, log=..., progress=...)
    wm, params, camera, hand_eye = load_world_model(out_dir, tokenizer_dir)
    frames = wm.rollout(params, context [B,p,H,W,3] uint8, actions [B,p+L,8], camera, hand_eye, rng)

On disk (out_dir):
  checkpoints/       orbax train-state checkpoints (resume at the same step, same data order)
  params/            EMA DiT parameters
  world_model.json   spec, cond_scale, latent stats, camera, hand_eye, tokenizer dir, training summary
  samples/step_*.png rows per clip: context | generated | ground truth (EMA weights)
The DMD-style baseline trains its single-frame generator with the same function (baselines/dmd.py).
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import flow, geometry, parallel, video, workdir
from wmdagger_jax.aggregation import objects
from wmdagger_jax.data import windows as wlib
from wmdagger_jax.data.episodes import shared_camera
from wmdagger_jax.models.dit import VideoDiT
from wmdagger_jax.models.tokenizer import LatentStats
from wmdagger_jax.models.world_model import (WorldModel, WorldModelSpec, condition_scale, flow_training_loss,
                                             frame_actions, residual_scale, to_target, window_psnr_ssim)
from wmdagger_jax.training import params as params_lib
from wmdagger_jax.training import trainer
from wmdagger_jax.training.tokenizer import encode_frames, load_tokenizer

META_FILE = "world_model.json"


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
  w = wlib.wm_windows(episodes, p, q, lazy_images=True, short="skip")
  images = w["images"]
  acts = frame_actions(w["poses"], w["gripper"], w["actions"], condition_source)
  return LatentWindows(latents_flat, images.grid, acts, images.flat, np.asarray(w["episode"]))


def make_loss_fn(wm: WorldModel, graphdef, camera, hand_eye, cfg):
  """loss(params, batch, rng) for training.steps.make_train_step. batch: {"rows" [B] int32 (window
  indices, sharded on the data axis), "latents" [M, h, w, C], "grid" [N, T] int32, "actions" [N, T, 8]}:
  the whole training set stays on the device (replicated, placed once) and each step gathers its
  windows there, so the host only sends B integers a step."""
  def loss_fn(params, batch, rng):
    rows = batch["rows"]
    latents = batch["latents"][batch["grid"][rows]]  # [B, T, h, w, C]
    cond = wm.scaled_conditions(batch["actions"][rows], camera, hand_eye, latents[:, :wm.spec.context_frames])
    return flow_training_loss(nnx.merge(graphdef, params), latents, cond, rng,
                              context_frames=wm.spec.context_frames, timestep_sampling=cfg.timestep_sampling,
                              logit_mean=cfg.logit_mean, logit_std=cfg.logit_std, loss_weighting=cfg.loss_weighting,
                              cond_dropout=cfg.cond_dropout, context_noise=cfg.context_noise,
                              target=wm.spec.target, residual_scale=wm.spec.residual_scale)
  return loss_fn


def window_arrays(win: LatentWindows) -> dict:
  """The "latents" f32 [M, h, w, C], "grid" int32 [N, T] and "actions" f32 [N, T, 8] every batch holds."""
  return {"latents": np.asarray(win.latents, np.float32), "grid": np.asarray(win.grid, np.int32),
          "actions": np.asarray(win.actions, np.float32)}


def device_windows(win: LatentWindows, mesh) -> dict:
  """`window_arrays(win)` placed replicated on the mesh once (the trainer does this for its batches)."""
  return jax.device_put(window_arrays(win), parallel.replicated(mesh))


def evaluate_condition(wm: WorldModel, params, win: LatentWindows, rows: np.ndarray, camera, hand_eye, rng, *,
                       num_steps: int, sampler: str, batch: int = 32, guidance: float = 1.0, classes=None) -> dict:
  """PSNR/SSIM against the ground truth of predictions for windows `rows` with
    true      their own actions,
    shuffled  the actions of the window half the list away (another motion, relative to its own anchor),
    zero      every frame's vector = the anchor's, the last context frame's (no motion),
  plus two references without the DiT: copy_last (every target frame = the last context frame) and
  recon (the tokenizer's reconstruction of the true target frames: the ceiling). guidance: the
  classifier-free guidance the predictions are sampled with. With the scene's objects.ColourClasses
  (sim data), "objects": {variant: {object: IoU}} of those five against the truth (objects.object_fidelity),
  whether the scene's objects move as the condition says."""
  p = wm.spec.context_frames
  acts = win.actions[rows]
  shuffled = acts[np.roll(np.arange(len(rows)), max(1, len(rows) // 2))]
  zero = np.repeat(acts[:, p - 1:p], acts.shape[1], axis=1)
  truth = win.images[win.grid[rows, p:]]
  ctx = win.images[win.grid[rows, :p]]
  out, frames = {}, {}
  for name, a in (("true", acts), ("shuffled", shuffled), ("zero", zero)):
    preds = []
    for i in range(0, len(rows), batch):
      preds.append(np.asarray(wm.predict(params, ctx[i:i + batch], a[i:i + batch], camera, hand_eye,
                                         jax.random.fold_in(rng, i), num_steps=num_steps, sampler=sampler,
                                         guidance=guidance)))
    frames[name] = np.concatenate(preds)
    out[f"psnr_{name}"], out[f"ssim_{name}"] = window_psnr_ssim(frames[name], truth)
  frames["copy_last"] = np.repeat(ctx[:, -1:], truth.shape[1], axis=1)
  out["psnr_copy_last"], out["ssim_copy_last"] = window_psnr_ssim(frames["copy_last"], truth)
  frames["recon"] = np.asarray(wm.reconstruct(params, truth, batch))
  out["psnr_recon"], out["ssim_recon"] = window_psnr_ssim(frames["recon"], truth)
  if classes is not None:
    out["objects"] = {name: {obj: v["iou"] for obj, v in objects.object_fidelity(f, truth, classes).items()}
                      for name, f in frames.items()}
  return out


FLOW_GAP_VARIANTS = ("true", "shuffled", "zero")


def flow_loss_gap(wm: WorldModel, params, win: LatentWindows, rows: np.ndarray, camera, hand_eye,
                  lams=(0.5, 0.9), seeds: int = 2, variants: tuple[str, ...] = ("true", "zero")) -> dict:
  """Held-out rectified-flow loss (velocity MSE of the normalised latents) at fixed noise levels lambda,
  with the windows' true per-frame vectors, with zero motion (every vector = the anchor's) and, if
  asked, with the vectors of other windows ("shuffled": rolled by half the rows): the most direct
  measure of how much the DiT's velocity uses the condition (sampled frames can look alike while this
  already differs). Returns {"flow_loss_true_lam0.5": ..., "flow_loss_zero_lam0.5": ...}."""
  unknown = set(variants) - set(FLOW_GAP_VARIANTS)
  if unknown:
    raise ValueError(f"flow_loss_gap: unknown variants {sorted(unknown)}; expected some of {FLOW_GAP_VARIANTS}")
  p = wm.spec.context_frames
  lat = jnp.asarray(win.latents[win.grid[rows]])
  acts = win.actions[rows]
  every = {"true": acts, "shuffled": acts[np.roll(np.arange(len(rows)), max(1, len(rows) // 2))],
           "zero": np.repeat(acts[:, p - 1:p], acts.shape[1], axis=1)}
  variants = {name: every[name] for name in variants}
  dit = wm.dit(params["dit"])

  @jax.jit
  def loss(a, lam, key):
    cond = wm.scaled_conditions(a, camera, hand_eye, lat[:, :p])
    x = to_target(lat, p, wm.spec.target, wm.spec.residual_scale)
    eps = jax.random.normal(key, x.shape)
    z = jnp.concatenate([lat[:, :p], flow.interpolate(x, eps, jnp.full((len(rows),), lam))], axis=1)
    lam_frames = jnp.concatenate([jnp.zeros((len(rows), p)), jnp.full((len(rows), x.shape[1]), lam)], axis=1)
    return flow.flow_loss(dit(z, cond, lam_frames)[:, p:], x, eps).mean()

  return {f"flow_loss_{name}_lam{lam}": float(np.mean([loss(jnp.asarray(a), lam, jax.random.key(k))
                                                         for k in range(seeds)]))
          for lam in lams for name, a in variants.items()}


def save_samples(path, wm, params, win, rows, camera, hand_eye, rng, num_steps, sampler, guidance=1.0):
  p = wm.spec.context_frames
  ctx = win.images[win.grid[rows, :p]]
  gen = np.asarray(wm.predict(params, ctx, win.actions[rows], camera, hand_eye, rng, num_steps=num_steps,
                              sampler=sampler, guidance=guidance))
  truth = win.images[win.grid[rows, p:]]
  blank = np.zeros_like(ctx)
  top = np.concatenate([ctx, gen], axis=1)        # context | generated
  bottom = np.concatenate([blank, truth], axis=1)  # (blank) | ground truth
  video.write_png(path, [r for pair in zip(top, bottom) for r in pair])


def train_world_model(config, episodes, tokenizer_dir, out_dir, *, log: Callable[[int, dict], None] | None = None,
                      progress=None, mesh=None) -> dict:
  """Trains the DiT of config.world_model on the windows of `episodes` in the latent space of the
  tokenizer in tokenizer_dir (training/tokenizer.py); writes out_dir (module docstring). The windows
  of the last episode are held out (when there are several) for the sample images and the checks of
  the conditioning (`evaluate_condition`, `flow_loss_gap`), whose values make the returned summary."""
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
  some_rows = train_rows[:: max(1, len(train_rows) // 512)]
  cond_scale = condition_scale(spec, win.actions[some_rows], camera, hand_eye)
  if spec.target == "residual":
    spec = dataclasses.replace(spec, residual_scale=residual_scale(win.latents, win.grid, p, some_rows))
  wm = WorldModel(spec, stats, cond_scale)
  dit = params_lib.init_module(lambda: VideoDiT(spec.dit, rngs=nnx.Rngs(config.seed)))  # one compile, same values
  vae_params = jax.device_put(nnx.state(vae, nnx.Param), parallel.replicated(mesh))
  show = held_rows[np.linspace(0, len(held_rows) - 1, min(4, len(held_rows))).astype(int)]

  def sample_hook(step, st):
    if parallel.is_main_process():
      save_samples(out_dir / "samples" / f"step_{step:07d}.png", wm, {"tokenizer": vae_params, "dit": st.ema_params},
                   win, show, camera, hand_eye, jax.random.key(step), cfg.sample_steps, cfg.sampler, cfg.guidance)

  meta = {"spec": spec.to_dict(), "cond_scale": cond_scale.tolist(), "latent_stats": stats.to_dict()}
  # each batch: B window rows drawn from the training windows (the windows themselves stay on the devices)
  batches = trainer.host_batches({"rows": train_rows.astype(np.int32)}, cfg.batch_size, seed=config.seed,
                                 sampling="draws", stream=(1,))
  result = trainer.fit(dit, lambda graphdef: make_loss_fn(wm, graphdef, camera, jnp.asarray(hand_eye), cfg), batches,
                       trainer.FitConfig.from_section(cfg, "world_model"), rng=jax.random.key(config.seed + 1),
                       checkpoint_dir=out_dir / "checkpoints", params_dir=out_dir / "params",
                       device_data=window_arrays(win), log=log, log_every=config.run.log_every, progress=progress,
                       hooks=[(cfg.sample_every, sample_hook)], meta=meta, mesh=mesh)
  params_all = {"tokenizer": vae_params, "dit": result.ema_params}
  sample_hook(cfg.steps, result.state)
  eval_rows = held_rows[np.linspace(0, len(held_rows) - 1, min(64, len(held_rows))).astype(int)]
  gap = evaluate_condition(wm, params_all, win, eval_rows, camera, hand_eye, jax.random.key(7),
                           num_steps=cfg.sample_steps, sampler=cfg.sampler, guidance=cfg.guidance,
                           classes=objects.sim_task_classes(episodes[-1].get("task", "")))
  objects_iou = gap.pop("objects", None)
  if cfg.guidance != 1.0:  # the same model without guidance, for comparison
    g1 = evaluate_condition(wm, params_all, win, eval_rows, camera, hand_eye, jax.random.key(7),
                            num_steps=cfg.sample_steps, sampler=cfg.sampler)
    gap.update({f"{k}_no_guidance": v for k, v in g1.items() if k.endswith(("true", "zero", "shuffled"))})
  gap.update(flow_loss_gap(wm, params_all, win, eval_rows[:32], camera, hand_eye))
  summary = {"num_windows": int(len(train_rows)), "held_out_windows": int(len(held_rows)),
             **{k: round(v, 4) for k, v in gap.items()}}
  if objects_iou is not None:
    summary["objects_iou"] = objects_iou
  workdir.write_json(out_dir / META_FILE, {
      **meta, "camera": geometry.camera_to_dict(camera), "hand_eye": np.asarray(hand_eye).tolist(),
      "tokenizer_dir": str(tokenizer_dir.name), "summary": summary})
  return summary


def load_world_model(stage_dir, tokenizer_dir):
  """(WorldModel, params {"tokenizer", "dit"}, Camera, hand_eye [4,4]) from completed stage dirs."""
  stage_dir = pathlib.Path(stage_dir)
  meta = params_lib.read_meta(stage_dir, META_FILE, "world_model")
  spec = WorldModelSpec.from_dict(meta["spec"])
  wm = WorldModel(spec, LatentStats.from_dict(meta["latent_stats"]), np.asarray(meta["cond_scale"], np.float32))
  vae, _ = load_tokenizer(tokenizer_dir)
  dit_like = nnx.state(params_lib.abstract_module(lambda: VideoDiT(spec.dit, rngs=nnx.Rngs(0))), nnx.Param)
  params = {"tokenizer": nnx.state(vae, nnx.Param), "dit": params_lib.load_params(stage_dir / "params", dit_like)}
  return wm, params, geometry.camera_from_dict(meta["camera"]), np.asarray(meta["hand_eye"], np.float32)
