"""The visuomotor policy of the paper's "Policy Training": eye-in-hand image -> action chunk.

  A_t = pi(I_t) = [a_t, ..., a_{t+H-1}]   (action chunking, Fu et al. 2024)

`PolicyNet` (Flax NNX) is a small convolutional encoder trained from scratch (channels
`policy.encoder_channels`, each stage a stride-2 3x3 conv and a 3x3 conv, GroupNorm + SiLU), flattened
and projected to `hidden_size`, optionally concatenated with the proprioceptive pose (off by default,
as in the paper), and one of two heads:

  head="mse":  an MLP regresses the normalised chunk [H, D]; loss = the paper's MSE
               L = E[1/H sum_i ||a_hat_{t+i} - a_{t+i}||^2], restricted to the steps that
               `action_pad_mask` marks as real (a chunk running past an episode's end is padded).
  head="flow": GR00T-style flow matching: an MLP predicts the rectified-flow velocity of the chunk
               given the image feature, the noisy chunk z_lam and lam; sampling takes `flow_steps`
               Euler steps from noise (wmdagger_jax.flow conventions: lam = 1 noise, lam = 0 data).

D is the normalised action width: 3 + 6 + 1 (rotation_repr "6d") or 3 + 4 + 1 ("quat"). The model
never sees units: actions are normalised by the training set's statistics outside it.

Everything below the module is a pure function of (module, arrays), to be used functionally:
`nnx.split` once, `nnx.merge` inside a jitted step.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from wmdagger_jax import flow as wm_flow
from wmdagger_jax.models import layers

HEADS = ("mse", "flow")


@dataclasses.dataclass(frozen=True)
class PolicySpec:
  """PolicyNet's hyper-parameters: images (H, W) pixels, `horizon` actions of `action_dim` per chunk,
  the conv encoder's widths, the MLP width, the head ("mse" or "flow"), proprioception on/off."""

  image_size: tuple
  horizon: int
  action_dim: int
  encoder_channels: tuple = (32, 64, 128, 256)
  hidden_size: int = 512
  head: str = "mse"
  use_proprio: bool = False

  def to_dict(self) -> dict:
    """JSON-able fields (policy.json's "model"; tuples as lists); `from_dict` inverts it."""
    return {**dataclasses.asdict(self), "image_size": list(self.image_size),
            "encoder_channels": list(self.encoder_channels)}

  @classmethod
  def from_dict(cls, d: dict) -> "PolicySpec":
    return cls(**{**d, "image_size": tuple(d["image_size"]), "encoder_channels": tuple(d["encoder_channels"])})

  def kwargs(self) -> dict:
    """PolicyNet's keyword arguments (without rngs)."""
    return dataclasses.asdict(self)


class PolicyNet(nnx.Module):
  """image float32 [B, H, W, 3] in [0, 1] (+ proprio [B, P]) -> chunk [B, horizon, action_dim].

  proprio (if use_proprio) is data.windows.policy_samples' "proprio": the normalised observed
  [t, rot, gripper], P = action_dim values (proprio_dim overrides).
  """

  def __init__(self, *, image_size: tuple[int, int], horizon: int, action_dim: int,
               encoder_channels=(32, 64, 128, 256), hidden_size: int = 512, head: str = "mse",
               use_proprio: bool = False, proprio_dim: int | None = None, rngs: nnx.Rngs):
    if head not in HEADS:
      raise ValueError(f"policy.head={head!r}; expected one of {HEADS}")
    h, w = image_size
    n = len(encoder_channels)
    if h % (2 ** n) or w % (2 ** n):
      raise ValueError(f"sim.image_size={tuple(image_size)} must be divisible by 2**len(policy.encoder_channels)"
                       f" = {2 ** n}")
    self.horizon, self.action_dim, self.head, self.use_proprio = horizon, action_dim, head, use_proprio
    kw = dict(param_dtype=jnp.float32, rngs=rngs)
    convs, norms, c_in = [], [], 3
    for c in encoder_channels:
      convs += [nnx.Conv(c_in, c, (3, 3), strides=(2, 2), **kw), nnx.Conv(c, c, (3, 3), **kw)]
      norms += [nnx.GroupNorm(c, num_groups=layers._groups(c), **kw) for _ in range(2)]
      c_in = c
    self.convs, self.norms = nnx.List(convs), nnx.List(norms)
    flat = (h // 2 ** n) * (w // 2 ** n) * c_in
    self.proj = nnx.Linear(flat, hidden_size, **kw)
    self.proj_norm = nnx.LayerNorm(hidden_size, **kw)
    feat = hidden_size + ((proprio_dim or action_dim) if use_proprio else 0)
    out = horizon * action_dim
    if head == "mse":
      self.mlp = nnx.List([nnx.Linear(feat, hidden_size, **kw), nnx.Linear(hidden_size, hidden_size, **kw),
                           nnx.Linear(hidden_size, out, **kw)])
    else:
      self.t_embed = nnx.Linear(hidden_size, hidden_size, **kw)
      self.mlp = nnx.List([nnx.Linear(feat + out + hidden_size, hidden_size, **kw),
                           nnx.Linear(hidden_size, hidden_size, **kw), nnx.Linear(hidden_size, out, **kw)])
    self.hidden_size = hidden_size

  def encode(self, image, proprio=None):
    """image [B, H, W, 3] float in [0, 1], proprio [B, P] or None -> feature [B, F]."""
    x = image * 2.0 - 1.0
    for conv, norm in zip(self.convs, self.norms):
      x = jax.nn.silu(norm(conv(x)))
    x = self.proj_norm(self.proj(x.reshape(x.shape[0], -1)))
    x = jax.nn.silu(x)
    if self.use_proprio:
      if proprio is None:
        raise ValueError("this policy was built with policy.use_proprio=True and needs proprio [B, P]")
      x = jnp.concatenate([x, proprio.astype(x.dtype)], axis=-1)
    return x

  def _mlp(self, x):
    for i, lin in enumerate(self.mlp):
      x = lin(x)
      if i < len(self.mlp) - 1:
        x = jax.nn.gelu(x)
    return x

  def regress(self, feat):
    """MSE head: feature [B, F] -> chunk [B, H, D]."""
    return self._mlp(feat).reshape(feat.shape[0], self.horizon, self.action_dim)

  def velocity(self, feat, z, lam):
    """Flow head: feature [B, F], noisy chunk z [B, H, D], lam [B] in [0, 1] -> velocity [B, H, D]."""
    temb = jax.nn.silu(self.t_embed(layers.timestep_embedding(lam * 1000.0, self.hidden_size)))
    x = jnp.concatenate([feat, z.reshape(z.shape[0], -1), temb], axis=-1)
    return self._mlp(x).reshape(z.shape)


# --------------------------------------------------------------------------------------------------
# Pure functions around the module.


def augment(rng, images, shift: int, color_jitter: float):
  """Training augmentation, jit-able. images uint8 [B, H, W, 3] -> float32 [B, H, W, 3] in [0, 1].

  Random shift: each image is edge-padded by `shift` pixels and cropped back at a uniform random
  offset in [0, 2 shift] (DrQ). Colour jitter: per image, brightness (additive, +-jitter), contrast and
  saturation (multiplicative, 1 +- jitter), then clipped to [0, 1]. shift = 0 and jitter = 0 give the
  identity (images / 255).
  """
  x = images.astype(jnp.float32) / 255.0
  b, h, w, _ = x.shape
  k_shift, k_b, k_c, k_s = jax.random.split(rng, 4)
  if shift > 0:
    padded = jnp.pad(x, ((0, 0), (shift, shift), (shift, shift), (0, 0)), mode="edge")
    offs = jax.random.randint(k_shift, (b, 2), 0, 2 * shift + 1)
    x = jax.vmap(lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1], 0), (h, w, 3)))(padded, offs)
  if color_jitter > 0:
    u = lambda k: jax.random.uniform(k, (b, 1, 1, 1), minval=-color_jitter, maxval=color_jitter)
    x = x + u(k_b)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - mean) * (1.0 + u(k_c)) + mean
    gray = x.mean(axis=-1, keepdims=True)
    x = (x - gray) * (1.0 + u(k_s)) + gray
    x = jnp.clip(x, 0.0, 1.0)
  return x


def masked_mse(pred, target, mask):
  """The paper's chunk MSE over real steps. pred, target [B, H, D]; mask [B, H] (1 real, 0 pad).

  = sum_{b,i} mask_bi ||pred_bi - target_bi||^2 / sum_{b,i} mask_bi   (squared L2 over D, mean over
  the real steps of the batch; equals E[1/H sum_i ||.||^2] when nothing is padded).
  """
  sq = jnp.sum(jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32)), axis=-1)
  m = mask.astype(jnp.float32)
  return jnp.sum(sq * m) / jnp.maximum(jnp.sum(m), 1.0)


def loss_fn(model: PolicyNet, batch: dict, rng, *, augment_shift: int = 0, color_jitter: float = 0.0):
  """Training loss of one batch; returns (loss, metrics).

  batch: "image" uint8 [B, H, W, 3], "actions" f32 [B, H, D] (normalised), "action_pad_mask" [B, H],
  "proprio" f32 [B, P] (normalised; used only if the model was built with use_proprio).
  """
  k_aug, k_t, k_eps = jax.random.split(rng, 3)
  image = augment(k_aug, batch["image"], augment_shift, color_jitter)
  feat = model.encode(image, batch.get("proprio"))
  a, mask = batch["actions"], batch["action_pad_mask"]
  if model.head == "mse":
    loss = masked_mse(model.regress(feat), a, mask)
  else:
    lam = wm_flow.sample_timesteps(k_t, (a.shape[0],), "uniform")
    eps = jax.random.normal(k_eps, a.shape, a.dtype)
    z = wm_flow.interpolate(a, eps, lam)
    loss = masked_mse(model.velocity(feat, z, lam), wm_flow.velocity_target(a, eps), mask)
  return loss, {"loss": loss}


def predict(model: PolicyNet, image, proprio=None, rng=None, flow_steps: int = 4):
  """Normalised chunk [B, H, D] for uint8 images [B, H, W, 3] (no augmentation). The flow head
  starts from Gaussian noise drawn from `rng` (a fixed key if None: deterministic actions)."""
  feat = model.encode(image.astype(jnp.float32) / 255.0, proprio)
  if model.head == "mse":
    return model.regress(feat)
  rng = jax.random.key(0) if rng is None else rng
  z1 = jax.random.normal(rng, (image.shape[0], model.horizon, model.action_dim), jnp.float32)

  def velocity_fn(z, lam):
    return model.velocity(feat, z, jnp.full((z.shape[0],), lam, jnp.float32))

  return wm_flow.euler_sample(velocity_fn, z1, flow_steps)
