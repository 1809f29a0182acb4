"""Rectified flow (Liu et al. 2022; SD3's timestep sampling), pure functions.

Convention of the paper: noise level lambda in [0, 1], lambda = 0 is data, lambda = 1 is noise:
  z_lambda = (1 - lambda) x + lambda eps,        eps ~ N(0, I)
  dz/dlambda = eps - x  (the velocity the network predicts).
Sampling integrates dz/dlambda = v(z, lambda) from lambda = 1 (pure noise) down to lambda = 0.

`lam` arrays may have fewer axes than `x` (e.g. one lambda per clip [B] or per frame [B, T] for a latent
video [B, T, h, w, C]); they are broadcast over the trailing axes of `x`.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp

SAMPLING_KINDS = ("logit_normal", "uniform")
WEIGHT_KINDS = ("none", "logit_normal")
SAMPLERS = ("euler", "heun")


def _expand(lam, x):
  """lam [*prefix] -> [*prefix, 1, ...] broadcastable against x [*prefix, ...]."""
  lam = jnp.asarray(lam, x.dtype)
  if lam.ndim > x.ndim or x.shape[:lam.ndim] != lam.shape:
    if lam.ndim == 0:
      return lam
    raise ValueError(f"lambda of shape {lam.shape} is not a prefix of x's shape {x.shape}")
  return lam.reshape(lam.shape + (1,) * (x.ndim - lam.ndim))


def interpolate(x, eps, lam):
  """z_lambda = (1 - lambda) x + lambda eps. x, eps [*S]; lam [*prefix of S] or scalar."""
  lam = _expand(lam, x)
  return (1.0 - lam) * x + lam * eps


def velocity_target(x, eps):
  """The rectified-flow target dz/dlambda = eps - x."""
  return eps - x


def sample_timesteps(rng, shape, kind: str = "logit_normal", mean: float = 0.0, std: float = 1.0):
  """lambda in (0, 1) of `shape`: logit-normal (SD3: sigmoid(N(mean, std^2))) or uniform."""
  if kind == "logit_normal":
    return jax.nn.sigmoid(mean + std * jax.random.normal(rng, shape))
  if kind == "uniform":
    return jax.random.uniform(rng, shape, minval=1e-5, maxval=1.0 - 1e-5)
  raise ValueError(f"timestep sampling kind {kind!r}; expected one of {SAMPLING_KINDS}")


def loss_weight(lam, kind: str = "none", mean: float = 0.0, std: float = 1.0):
  """w(lambda): "none" -> 1; "logit_normal" -> the logit-normal density at lambda (SD3 eq. 19), which
  used with uniform lambda gives the same expected loss as logit-normal sampling without weights."""
  lam = jnp.asarray(lam, jnp.float32)
  if kind == "none":
    return jnp.ones_like(lam)
  if kind == "logit_normal":
    lam = jnp.clip(lam, 1e-6, 1.0 - 1e-6)
    logit = jnp.log(lam) - jnp.log1p(-lam)
    return jnp.exp(-0.5 * ((logit - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi) * lam * (1 - lam))
  raise ValueError(f"loss weighting {kind!r}; expected one of {WEIGHT_KINDS}")


def flow_loss(v_pred, x, eps, weight=None):
  """Per-example mean squared velocity error w(lambda) ||v_pred - (eps - x)||^2, averaged over every
  axis but the first. weight: [B] or None."""
  err = jnp.square(v_pred.astype(jnp.float32) - velocity_target(x, eps).astype(jnp.float32))
  per = err.reshape(err.shape[0], -1).mean(axis=1)
  return per if weight is None else per * weight


def timestep_grid(num_steps: int, shift: float = 1.0):
  """num_steps + 1 noise levels from 1 down to 0. shift > 1 spends more steps at high noise (SD3's
  lambda' = s lambda / (1 + (s - 1) lambda))."""
  lam = jnp.linspace(1.0, 0.0, num_steps + 1)
  return shift * lam / (1.0 + (shift - 1.0) * lam)


def euler_sample(velocity_fn: Callable, z1, num_steps: int, shift: float = 1.0):
  """Integrates dz/dlambda = velocity_fn(z, lam) from lambda = 1 (z1) to 0 with explicit Euler.

  velocity_fn(z [*S], lam scalar f32) -> [*S]. num_steps is static; the loop is one lax.scan, so a
  jitted caller compiles one program for a whole batch. Returns z_0 [*S].
  """
  grid = timestep_grid(num_steps, shift)

  def body(z, lams):
    lam, lam_next = lams
    v = velocity_fn(z, lam)
    return (z + (lam_next - lam) * v.astype(z.dtype)), None

  z, _ = jax.lax.scan(body, z1, (grid[:-1], grid[1:]))
  return z


def heun_sample(velocity_fn: Callable, z1, num_steps: int, shift: float = 1.0):
  """Heun's 2nd-order method (trapezoidal predictor-corrector) over the same grid as euler_sample:
  2 velocity evaluations per step."""
  grid = timestep_grid(num_steps, shift)

  def body(z, lams):
    lam, lam_next = lams
    h = lam_next - lam
    v1 = velocity_fn(z, lam).astype(z.dtype)
    z_pred = z + h * v1
    v2 = velocity_fn(z_pred, lam_next).astype(z.dtype)
    return z + 0.5 * h * (v1 + v2), None

  z, _ = jax.lax.scan(body, z1, (grid[:-1], grid[1:]))
  return z


def sample(velocity_fn: Callable, z1, num_steps: int, sampler: str = "euler", shift: float = 1.0):
  """Dispatches to euler_sample / heun_sample by name."""
  if sampler == "euler":
    return euler_sample(velocity_fn, z1, num_steps, shift)
  if sampler == "heun":
    return heun_sample(velocity_fn, z1, num_steps, shift)
  raise ValueError(f"sampler {sampler!r}; expected one of {SAMPLERS}")
