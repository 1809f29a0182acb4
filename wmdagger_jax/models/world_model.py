"""EAC-WM: tokenizer + video DiT + rectified flow, conditioned on Action2Image ray maps.

f_theta(I_{t-p:t}, a_{t-p:t+q}) -> I_{t:t+q}   (paper eq. 1)

Latents: frames are encoded by the VAE (posterior mean) and normalised by `LatentStats`. The condition
C_geo of a window is `geometry.action2image(anchor = the [t, q, g] of the last context frame, the
[t, q, g] of all p + q frames, camera, hand_eye)` computed directly on the latent grid (camera.resize),
vmapped over the batch (camera and hand_eye shared), then divided by per-channel RMS `cond_scale`
measured on the training windows (translations are centimetres; this makes every channel O(1)).
The encoding is `spec.condition` ("action2image" [ΔO, ΔD, g] or "plucker" [o x d, d, g]), its vectors in
the world frame (the paper) or the anchor camera's (`spec.condition_frame`), and action2image's ray
shift ΔD unit-normalised (the paper) or raw (`spec.ray_shift`; geometry.action2image says why it matters:
a unit ΔD tells where each ray turns but not by how much, and is exactly 0 for a pure translation).

Which [t, q, g] places frame i's camera is `spec.condition_source` (`frame_actions`):
  "pose"    [pose[i], gripper[i]], the frame's own recorded end-effector pose: the ray map of frame i
            describes image i, and the anchor is the pose of the last context frame (the paper's
            "relative to the last context frame"). The default.
  "action"  action[i], the target commanded after frame i (docs/DESIGN.md), i.e. about the pose of frame
            i+1: every ray map is one step ahead of its image. Measured worse (RESULTS.md); kept so
            that the comparison can be rerun and for datasets whose poses are unreliable.
The `actions` arguments below are these per-frame vectors, whichever the source.

Functional API (params = {"tokenizer": nnx.State, "dit": nnx.State}):
  wm = WorldModel(spec, latent_stats, cond_scale)
  wm.predict(params, context_frames [B,p,H,W,3] uint8, actions [B,p+q,8], camera, hand_eye, rng,
             num_steps=8, sampler="euler") -> uint8 [B,q,H,W,3]
  wm.rollout(params, context_frames [B,p,H,W,3], actions [B,p+L,8], camera, hand_eye, rng, ...)
             -> uint8 [B,L,H,W,3], any L >= 1 (chunks of q; the last p frames become the context)
Both are jitted once per (shapes, num_steps, sampler).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from wmdagger_jax import flow, geometry
from wmdagger_jax.models.dit import DiTSpec, VideoDiT
from wmdagger_jax.models.tokenizer import VAE, LatentStats, TokenizerSpec, to_pixels, to_uint8

COND_CHANNELS = 7
TARGETS = ("frame", "residual")


def condition_channels(latent_channels: int, reprojected: bool) -> int:
  """Channels of the DiT's condition: the ray map's COND_CHANNELS, plus the reprojected context latent
  (latent_channels) and its validity when the world model is conditioned on it (`reprojected_context`)."""
  return COND_CHANNELS + (latent_channels + 1 if reprojected else 0)


@dataclasses.dataclass(frozen=True)
class WorldModelSpec:
  """The world model's hyper-parameters: p context and q predicted frames a call, image size (H, W)
  pixels, the tokenizer's and the DiT's specs, and the condition's encoding (module docstring)."""

  context_frames: int
  future_frames: int
  image_size: tuple
  tokenizer: TokenizerSpec
  dit: DiTSpec
  condition: str = "action2image"
  condition_frame: str = "world"
  condition_source: str = "pose"
  ray_shift: str = "unit"
  # what the DiT's target tokens are (`TARGETS`): "frame", the frames' latents (the paper), or "residual",
  # their difference from the last context frame's latent divided by residual_scale (the RMS of those
  # differences on the training windows, measured when training starts), so that zero is "copy the anchor"
  target: str = "frame"
  residual_scale: float = 1.0
  # None (the paper): the ray map alone. A number z: the condition also holds, for every frame, the last
  # context frame's latent reprojected to that frame's camera through the table's plane z = this (world,
  # metres; geometry.plane_maps on the latent grid, as aggregation/reproject.py on pixels) and where it is valid
  # (`reprojected_context`): the DiT corrects a warp instead of inventing the scene's geometry
  reproject_plane_z: float | None = None

  def __post_init__(self):
    if self.target not in TARGETS:
      raise ValueError(f"world_model.target={self.target!r}; expected one of {TARGETS}")
    if not self.residual_scale > 0:
      raise ValueError(f"residual_scale={self.residual_scale} must be > 0")
    if self.dit.cond_channels != self.cond_channels:
      raise ValueError(f"the DiT takes {self.dit.cond_channels} condition channels, the condition has "
                       f"{self.cond_channels} (the ray map's {COND_CHANNELS}"
                       + (f" + the reprojected context's {self.tokenizer.latent_channels + 1})"
                          if self.reproject_plane_z is not None else ")"))

  def to_dict(self) -> dict:
    """JSON-able fields (world_model.json's "spec"); `from_dict` inverts it."""
    return {**dataclasses.asdict(self), "image_size": list(self.image_size), "tokenizer": self.tokenizer.to_dict(),
            "dit": self.dit.to_dict()}

  @classmethod
  def from_dict(cls, d: dict) -> "WorldModelSpec":
    """From `to_dict`'s output; world models saved before condition_source / ray_shift existed paired
    frame i with action[i] and normalised the ray shift (the paper's); those saved before `target`
    existed predicted the frames' latents."""
    d = {"condition_source": "action", "ray_shift": "unit", "target": "frame", "residual_scale": 1.0,
         "reproject_plane_z": None, **d}
    return cls(**{**d, "image_size": tuple(d["image_size"]), "tokenizer": TokenizerSpec.from_dict(d["tokenizer"]),
                  "dit": DiTSpec.from_dict(d["dit"])})

  @property
  def latent_hw(self) -> tuple[int, int]:
    f = self.tokenizer.downsample
    return self.image_size[0] // f, self.image_size[1] // f

  @property
  def cond_channels(self) -> int:
    """`condition_channels` of this spec (reprojected when `reproject_plane_z` is set)."""
    return condition_channels(self.tokenizer.latent_channels, self.reproject_plane_z is not None)

  @classmethod
  def from_config(cls, config, image_size=None) -> "WorldModelSpec":
    """From a full run config (sections data, sim, tokenizer, world_model)."""
    wm, data = config.world_model, config.data
    image_size = tuple(image_size or config.sim.image_size)
    tok = TokenizerSpec.from_config(config.tokenizer)
    f = tok.downsample
    if image_size[0] % f or image_size[1] % f:
      raise ValueError(f"image size {image_size} is not divisible by tokenizer.downsample={f}")
    latent_hw = (image_size[0] // f, image_size[1] // f)
    plane_z = float(data.table_plane_z) if wm.reproject_condition else None
    dit = DiTSpec(latent_channels=tok.latent_channels, latent_hw=latent_hw,
                  cond_channels=condition_channels(tok.latent_channels, plane_z is not None),
                  num_frames=data.context_frames + data.future_frames, patch_size=wm.patch_size,
                  hidden_size=wm.hidden_size, depth=wm.depth, num_heads=wm.num_heads, mlp_ratio=wm.mlp_ratio,
                  cond_injection=wm.cond_injection, attention=wm.attention, dtype=wm.dtype,
                  attention_impl=wm.attention_impl, null_condition=wm.cond_dropout > 0)
    return cls(data.context_frames, data.future_frames, image_size, tok, dit, wm.condition, wm.condition_frame,
               wm.condition_source, wm.ray_shift, wm.target, reproject_plane_z=plane_z)


CONDITION_SOURCES = ("pose", "action")


def frame_actions(pose, gripper, action, source: str):
  """The per-frame [t, q, g] vectors [..., 8] that place each frame's camera in C_geo (module
  docstring): pose [..., 7], gripper [...], action [..., 8] of the same frames."""
  if source == "pose":
    return np.concatenate([np.asarray(pose, np.float32), np.asarray(gripper, np.float32)[..., None]], axis=-1)
  if source == "action":
    return np.asarray(action, np.float32)
  raise ValueError(f"world_model.condition_source={source!r}; expected one of {CONDITION_SOURCES}")


def to_target(latents, context_frames: int, target: str = "frame", scale: float = 1.0):
  """The DiT's target tokens for windows of normalised latents [B, T, h, w, C] (`TARGETS`): the q
  frames' latents [B, q, ...] ("frame"), or their difference from the last context frame's latent
  divided by `scale` ("residual")."""
  x = latents[:, context_frames:]
  if target == "residual":
    x = (x - latents[:, context_frames - 1:context_frames]) / scale
  return x


def from_target(x, context_latents, target: str = "frame", scale: float = 1.0):
  """`to_target`'s inverse: the q frames' latents from target tokens x [B, q, ...] and the clean
  context latents [B, p, ...]."""
  if target == "residual":
    x = context_latents[:, -1:] + scale * x
  return x


def residual_scale(latents, grid, context_frames: int, rows=None) -> float:
  """RMS of the target frames' latent differences from the last context frame over windows `rows` of
  flat normalised latents [M, h, w, C] indexed by grid [N, T] (floored at 1e-3): the stored
  residual_scale."""
  rows = np.arange(len(grid)) if rows is None else np.asarray(rows)
  sq, n = 0.0, 0
  for i in range(0, len(rows), 256):
    g = grid[rows[i:i + 256]]
    anchor = np.asarray(latents[g[:, context_frames - 1:context_frames]], np.float64)
    d = np.asarray(latents[g[:, context_frames:]], np.float64) - anchor
    sq += float(np.sum(d * d))
    n += d.size
  return max(float(np.sqrt(sq / max(n, 1))), 1e-3)


def conditions(spec: WorldModelSpec, actions, camera, hand_eye):
  """Raw C_geo on the latent grid for windows of p + q actions: actions [B, T, 8] -> [B, T, h, w, 7]."""
  h, w = spec.latent_hw
  p = spec.context_frames
  fn = lambda a: geometry.action2image(a[p - 1], a, camera, hand_eye, kind=spec.condition,
                                       frame=spec.condition_frame, shift=spec.ray_shift, height=h, width=w)
  return jax.vmap(fn)(actions)


def reprojected_context(spec: WorldModelSpec, anchor_latents, actions, camera, hand_eye):
  """The last context frame's latent seen from every frame's camera: anchor_latents [B, h, w, C] (frame
  p - 1's), actions [B, T, 8] -> [B, T, h, w, C + 1], per frame the anchor latent sampled bilinearly where
  that frame's latent cells look through the plane z = spec.reproject_plane_z (geometry.plane_maps on
  the latent grid: the camera resized to it), 0 where they do not see it, and a last channel, 1 where a cell's
  sample lies inside the anchor's grid (bilinear weight of the inside cells). Frame p - 1 gets its own
  latent back where its cells see the table."""
  h, w = spec.latent_hw
  cam = camera.resize(h, w)
  p = spec.context_frames
  T = geometry.camera_pose(geometry.action_to_matrix(actions), jnp.asarray(hand_eye, jnp.float32))  # [B, T, 4, 4]

  def one(anchor, Ts):
    uv, valid = jax.vmap(lambda d: geometry.plane_maps(cam, Ts[p - 1], d, spec.reproject_plane_z))(Ts)
    x, y = uv[..., 0] - 0.5, uv[..., 1] - 0.5  # [T, h, w], cell centres at integers
    x0, y0 = jnp.floor(x), jnp.floor(y)
    out, weight = 0.0, 0.0
    for dx in (0, 1):
      for dy in (0, 1):
        xi, yi = x0 + dx, y0 + dy
        wgt = (1 - jnp.abs(x - xi)) * (1 - jnp.abs(y - yi))
        inside = valid & (xi >= 0) & (xi <= w - 1) & (yi >= 0) & (yi <= h - 1)
        wgt = jnp.where(inside, wgt, 0.0)
        cell = anchor[jnp.clip(yi, 0, h - 1).astype(jnp.int32), jnp.clip(xi, 0, w - 1).astype(jnp.int32)]
        out = out + wgt[..., None] * cell
        weight = weight + wgt
    return jnp.concatenate([out, weight[..., None]], axis=-1)

  return jax.vmap(one)(anchor_latents, T)


def condition_scale(spec: WorldModelSpec, actions, camera, hand_eye, batch: int = 64) -> np.ndarray:
  """Per-channel RMS of C_geo over windows actions [N, T, 8] (floored at 1e-3): the stored cond_scale."""
  fn = jax.jit(lambda a: jnp.mean(jnp.square(conditions(spec, a, camera, hand_eye)), axis=(0, 1, 2, 3)))
  sq, n = np.zeros(COND_CHANNELS), 0
  for i in range(0, len(actions), batch):
    a = jnp.asarray(actions[i:i + batch], jnp.float32)
    sq += np.asarray(fn(a)) * len(a)
    n += len(a)
  return np.maximum(np.sqrt(sq / max(n, 1)), 1e-3).astype(np.float32)


def flow_training_loss(dit: VideoDiT, latents, cond, rng, *, context_frames: int, timestep_sampling="logit_normal",
                       logit_mean=0.0, logit_std=1.0, loss_weighting="none", cond_dropout: float = 0.0,
                       context_noise: float = 0.0, target: str = "frame", residual_scale: float = 1.0):
  """Rectified-flow loss of the DiT on normalised latents [B, T, h, w, C] and scaled cond [B, T, h, w, 7].

  One lambda per clip for the q target frames; context frames carry no loss and stay clean with
  lambda = 0, unless context_noise > 0: then each context frame is noised to its own lambda, uniform
  in [0, context_noise], and the DiT is given that lambda (context-noise augmentation, as GameNGen and
  DIAMOND train against relying on the context's exact pixels; sampling keeps the context at 0).
  cond_dropout: the probability that a clip's ray map is dropped (the DiT's null condition), so that it
  can be sampled with classifier-free guidance. target / residual_scale: what the target tokens are
  (`to_target`; the context frames are latents either way). Returns (scalar loss, metrics).
  """
  p = context_frames
  b, t = latents.shape[:2]
  r_lam, r_eps = jax.random.split(rng)
  drop = None
  if cond_dropout > 0:  # its own key: without dropout every other draw is as before
    drop = jax.random.bernoulli(jax.random.fold_in(rng, 3), cond_dropout, (b,)).astype(jnp.float32)
  lam = flow.sample_timesteps(r_lam, (b,), timestep_sampling, logit_mean, logit_std)  # [B]
  x_ctx, x_tgt = latents[:, :p], to_target(latents, p, target, residual_scale)
  eps = jax.random.normal(r_eps, x_tgt.shape, x_tgt.dtype)
  lam_ctx = jnp.zeros((b, p))
  metrics = {}
  if context_noise > 0:  # its own keys (as cond_dropout's): without it every other draw is as before
    k_lam, k_eps = jax.random.split(jax.random.fold_in(rng, 5))
    lam_ctx = context_noise * jax.random.uniform(k_lam, (b, p))
    x_ctx = flow.interpolate(x_ctx, jax.random.normal(k_eps, x_ctx.shape, x_ctx.dtype), lam_ctx)
    metrics["context_lambda_mean"] = lam_ctx.mean()
  z = jnp.concatenate([x_ctx, flow.interpolate(x_tgt, eps, lam)], axis=1)
  lam_frames = jnp.concatenate([lam_ctx, jnp.broadcast_to(lam[:, None], (b, t - p))], axis=1)
  v = dit(z, cond, lam_frames, drop)
  per = flow.flow_loss(v[:, p:], x_tgt, eps, flow.loss_weight(lam, loss_weighting, logit_mean, logit_std))
  loss = per.mean()
  return loss, {"loss": loss, "lambda_mean": lam.mean(), **metrics}


class WorldModel:
  """Holds the specs and the (constant) normalisation statistics; the weights are passed as `params`."""

  def __init__(self, spec: WorldModelSpec, latent_stats: LatentStats, cond_scale):
    self.spec = spec
    self.latent_stats = latent_stats
    self.cond_scale = np.asarray(cond_scale, np.float32).reshape(COND_CHANNELS)
    self._vae_def = nnx.graphdef(nnx.eval_shape(lambda: VAE(spec.tokenizer, rngs=nnx.Rngs(0))))
    self._dit_def = nnx.graphdef(nnx.eval_shape(lambda: VideoDiT(spec.dit, rngs=nnx.Rngs(0))))
    self._predict = jax.jit(self._predict_impl, static_argnames=("num_steps", "sampler", "guidance"))
    self._rollout = jax.jit(self._rollout_impl, static_argnames=("num_steps", "sampler", "horizon", "guidance"))

  # -- building blocks, usable inside other jitted code ------------------------------------------
  def init_params(self, rng) -> dict:
    """Fresh (untrained) parameters {"tokenizer", "dit"}, initialised in one jitted call."""
    @jax.jit
    def init(rng):
      r1, r2 = jax.random.split(rng)
      vae = VAE(self.spec.tokenizer, rngs=nnx.Rngs(r1))
      dit = VideoDiT(self.spec.dit, rngs=nnx.Rngs(r2))
      return {"tokenizer": nnx.state(vae, nnx.Param), "dit": nnx.state(dit, nnx.Param)}
    return init(rng)

  def dit(self, dit_params) -> VideoDiT:
    return nnx.merge(self._dit_def, dit_params)

  def vae(self, vae_params) -> VAE:
    return nnx.merge(self._vae_def, vae_params)

  def encode(self, vae_params, frames_u8, chunk: int = 512):
    """uint8 [..., H, W, 3] -> normalised latents [..., h, w, C] (posterior means), `chunk` frames at a time."""
    lead = frames_u8.shape[:-3]
    vae = self.vae(vae_params)
    fn = lambda x: self.latent_stats.normalize(vae.encode(to_pixels(x))[0])
    z = _chunked(fn, frames_u8.reshape((-1,) + frames_u8.shape[-3:]), chunk)
    return z.reshape(lead + z.shape[1:])

  def reconstruct(self, params, frames_u8, batch: int = 256) -> np.ndarray:
    """The tokenizer's round trip decode(encode(x)) of uint8 frames [N, H, W, 3] (same shape), `batch`
    frames a call: the ceiling any world-model prediction in this latent space can reach.
    params: {"tokenizer": ...} (the dit entry is not read)."""
    fn = jax.jit(lambda x: self.decode(params["tokenizer"], self.encode(params["tokenizer"], x)))
    return np.concatenate([np.asarray(fn(frames_u8[i:i + batch])) for i in range(0, len(frames_u8), batch)])

  def decode(self, vae_params, latents, chunk: int = 512):
    """Normalised latents [..., h, w, C] -> uint8 [..., H, W, 3], `chunk` frames at a time (bounds the
    decoder's full-resolution activations for big rollout batches)."""
    lead = latents.shape[:-3]
    vae = self.vae(vae_params)
    fn = lambda z: to_uint8(vae.decode(self.latent_stats.denormalize(z)))
    img = _chunked(fn, latents.reshape((-1,) + latents.shape[-3:]), chunk)
    return img.reshape(lead + img.shape[1:])

  def scaled_conditions(self, actions, camera, hand_eye, context_latents=None):
    """actions [B, p+q, 8] -> C_geo / cond_scale [B, p+q, h, w, 7]; with spec.reproject_plane_z set, the
    normalised context latents [B, p, h, w, C] are also needed, and `reprojected_context` of the last one
    follows the ray map: [B, p+q, h, w, 7 + C + 1]."""
    cond = conditions(self.spec, actions, camera, hand_eye) / jnp.asarray(self.cond_scale)
    if self.spec.reproject_plane_z is None:
      return cond
    if context_latents is None:
      raise ValueError("this world model is conditioned on its reprojected context "
                       "(world_model.reproject_condition): pass the context latents")
    warped = reprojected_context(self.spec, context_latents[:, self.spec.context_frames - 1], actions, camera,
                                 hand_eye)
    return jnp.concatenate([cond, warped.astype(cond.dtype)], axis=-1)

  def sample_latents(self, dit_params, context_latents, cond, rng, num_steps: int, sampler: str,
                     guidance: float = 1.0):
    """Generates q target latents [B, q, h, w, C] given clean context latents [B, p, h, w, C] (the
    flow runs on the DiT's target tokens, spec.target; the frames' latents are returned either way).

    guidance w != 1: classifier-free guidance on the ray map, v = v_null + w (v_cond - v_null), both
    velocities from one call on the doubled batch (needs a DiT trained with cond_dropout > 0)."""
    guided = guidance != 1.0
    if guided and not self.spec.dit.null_condition:
      raise ValueError(f"world_model.guidance={guidance} needs a world model trained with cond_dropout > 0")
    dit = self.dit(dit_params)
    b, p = context_latents.shape[:2]
    q = self.spec.future_frames
    z1 = jax.random.normal(rng, (b, q) + context_latents.shape[2:], jnp.float32)

    def velocity(z, lam):
      lam_frames = jnp.concatenate([jnp.zeros((b, p)), jnp.full((b, q), lam)], axis=1)
      x = jnp.concatenate([context_latents, z], axis=1)
      if not guided:
        return dit(x, cond, lam_frames)[:, p:]
      drop = jnp.concatenate([jnp.zeros((b,)), jnp.ones((b,))])
      v = dit(jnp.concatenate([x, x]), jnp.concatenate([cond, cond]), jnp.concatenate([lam_frames, lam_frames]),
              drop)[:, p:]
      v_cond, v_null = v[:b], v[b:]
      return v_null + guidance * (v_cond - v_null)

    x = flow.sample(velocity, z1, num_steps, sampler)
    return from_target(x, context_latents, self.spec.target, self.spec.residual_scale)

  # -- public jitted entry points ----------------------------------------------------------------
  def _check(self, context_frames, actions, min_actions):
    p, (hh, ww) = self.spec.context_frames, self.spec.image_size
    if context_frames.ndim != 5 or context_frames.shape[1:] != (p, hh, ww, 3):
      raise ValueError(f"context_frames must be [B, {p}, {hh}, {ww}, 3] uint8, got {context_frames.shape}")
    if actions.ndim != 3 or actions.shape[0] != context_frames.shape[0] or actions.shape[2] != 8 \
        or actions.shape[1] < min_actions:
      raise ValueError(f"actions must be [B, >= {min_actions}, 8] with B={context_frames.shape[0]}, got "
                       f"{actions.shape}")

  def predict(self, params, context_frames, actions, camera, hand_eye, rng, num_steps: int = 8,
              sampler: str = "euler", guidance: float = 1.0):
    """One world-model call: q frames uint8 [B, q, H, W, 3] from p context frames and p + q actions."""
    self._check(context_frames, actions, self.spec.context_frames + self.spec.future_frames)
    if actions.shape[1] != self.spec.context_frames + self.spec.future_frames:
      raise ValueError(f"predict takes exactly p + q = {self.spec.context_frames + self.spec.future_frames} "
                       f"actions per clip, got {actions.shape[1]}; use rollout for longer horizons")
    return self._predict(params, context_frames, jnp.asarray(actions, jnp.float32), camera,
                         jnp.asarray(hand_eye, jnp.float32), rng, num_steps=num_steps, sampler=sampler,
                         guidance=float(guidance))

  def _predict_impl(self, params, context_frames, actions, camera, hand_eye, rng, num_steps, sampler, guidance):
    ctx = self.encode(params["tokenizer"], context_frames)
    cond = self.scaled_conditions(actions, camera, hand_eye, ctx)
    lat = self.sample_latents(params["dit"], ctx, cond, rng, num_steps, sampler, guidance)
    return self.decode(params["tokenizer"], lat)

  def rollout(self, params, context_frames, actions, camera, hand_eye, rng, num_steps: int = 8,
              sampler: str = "euler", guidance: float = 1.0):
    """Autoregressive generation of L = actions.shape[1] - p frames, uint8 [B, L, H, W, 3].

    Chunk k generates frames p + kq .. p + kq + q - 1 of the sequence from the p frames before them
    (real context first, generated ones later) and actions[kq : kq + p + q]; the action of the last
    context frame of each chunk is its Action2Image anchor. A last partial chunk repeats the final action.
    """
    p = self.spec.context_frames
    self._check(context_frames, actions, p + 1)
    horizon = actions.shape[1] - p
    return self._rollout(params, context_frames, jnp.asarray(actions, jnp.float32), camera,
                         jnp.asarray(hand_eye, jnp.float32), rng, num_steps=num_steps, sampler=sampler,
                         horizon=horizon, guidance=float(guidance))

  def _rollout_impl(self, params, context_frames, actions, camera, hand_eye, rng, num_steps, sampler, horizon,
                    guidance):
    p, q = self.spec.context_frames, self.spec.future_frames
    n_chunks = -(-horizon // q)
    pad = n_chunks * q - horizon
    if pad:
      actions = jnp.concatenate([actions, jnp.repeat(actions[:, -1:], pad, axis=1)], axis=1)
    ctx0 = self.encode(params["tokenizer"], context_frames)

    def chunk(ctx, k):
      acts = jax.lax.dynamic_slice_in_dim(actions, k * q, p + q, axis=1)
      cond = self.scaled_conditions(acts, camera, hand_eye, ctx)
      lat = self.sample_latents(params["dit"], ctx, cond, jax.random.fold_in(rng, k), num_steps, sampler, guidance)
      new_ctx = jnp.concatenate([ctx, lat], axis=1)[:, -p:]
      return new_ctx, lat

    _, lats = jax.lax.scan(chunk, ctx0, jnp.arange(n_chunks))  # [n_chunks, B, q, h, w, C]
    lats = jnp.moveaxis(lats, 0, 1).reshape((lats.shape[1], n_chunks * q) + lats.shape[3:])[:, :horizon]
    return self.decode(params["tokenizer"], lats)


def _chunked(fn, x, chunk: int):
  """fn over the leading axis of x in chunks (lax.map), padding the last chunk; one chunk: a plain call."""
  n = x.shape[0]
  if n <= chunk:
    return fn(x)
  k = -(-n // chunk)
  pad = k * chunk - n
  xp = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x
  out = jax.lax.map(fn, xp.reshape((k, chunk) + x.shape[1:]))
  return out.reshape((k * chunk,) + out.shape[2:])[:n]


def window_psnr_ssim(pred_u8, target_u8):
  """Mean PSNR (dB) and SSIM (Gaussian 11x11, sigma 1.5, on luma, Wang et al. 2004) of uint8 frames
  [..., H, W, 3]. Returns floats, computed with numpy/jax on the host."""
  x = jnp.asarray(pred_u8, jnp.float32) / 255.0
  y = jnp.asarray(target_u8, jnp.float32) / 255.0
  mse = jnp.mean(jnp.square(x - y), axis=(-3, -2, -1))
  psnr = jnp.mean(10.0 * jnp.log10(1.0 / jnp.maximum(mse, 1e-10)))
  return float(psnr), float(ssim(x, y))


@functools.partial(jax.jit, static_argnames=("win", "sigma"))
def ssim(x, y, win: int = 11, sigma: float = 1.5):
  """Mean SSIM of images in [0, 1] [..., H, W, 3], on luma (BT.601), 'valid' Gaussian windows (images
  smaller than win use a window of their smaller side, the same sigma)."""
  win = min(win, x.shape[-3], x.shape[-2])
  w = jnp.asarray([0.299, 0.587, 0.114], x.dtype)
  x = (x @ w).reshape((-1,) + x.shape[-3:-1])
  y = (y @ w).reshape((-1,) + y.shape[-3:-1])
  g = jnp.exp(-0.5 * ((jnp.arange(win) - (win - 1) / 2) / sigma) ** 2)
  g = g / g.sum()

  def blur(im):  # [N, H, W] -> 'valid' [N, H - win + 1, W - win + 1]: the separable Gaussian, rows then columns
    h, w_ = im.shape[-2:]
    rows = sum(g[i] * im[:, :, i:w_ - win + 1 + i] for i in range(win))
    return sum(g[i] * rows[:, i:h - win + 1 + i] for i in range(win))

  c1, c2 = 0.01 ** 2, 0.03 ** 2
  mx, my = blur(x), blur(y)
  sxx, syy, sxy = blur(x * x) - mx ** 2, blur(y * y) - my ** 2, blur(x * y) - mx * my
  s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2))
  return jnp.mean(s)
