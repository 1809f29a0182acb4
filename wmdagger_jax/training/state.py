"""Train state as a plain pytree, the optimiser and the EMA of the weights."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct


@struct.dataclass
class TrainState:
  step: jax.Array        # int32 scalar: updates applied so far
  params: Any            # float32 pytree (e.g. an nnx.State)
  opt_state: Any
  ema_params: Any        # exponential moving average of params (used for sampling / downstream)


def learning_rate_schedule(learning_rate: float, total_steps: int, warmup_steps: int, final_fraction: float = 0.0):
  """Linear warm-up from 0 to `learning_rate` over warmup_steps, then cosine decay to
  final_fraction * learning_rate at total_steps."""
  if total_steps <= warmup_steps:
    raise ValueError(f"total_steps={total_steps} must be > warmup_steps={warmup_steps}")
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=learning_rate, warmup_steps=max(warmup_steps, 1),
      decay_steps=total_steps, end_value=learning_rate * final_fraction)


def make_optimizer(learning_rate: float, total_steps: int, warmup_steps: int, weight_decay: float = 0.0,
                   grad_clip: float | None = 1.0, b1: float = 0.9, b2: float = 0.99):
  """AdamW with warm-up + cosine and global-norm clipping (clip before the update).

  Weight decay is applied to parameters with >= 2 dimensions only (kernels), not to biases/norm scales.
  Returns (optax.GradientTransformation, schedule).
  """
  schedule = learning_rate_schedule(learning_rate, total_steps, warmup_steps)
  mask = lambda params: jax.tree.map(lambda x: jnp.ndim(x) >= 2, params)
  parts = []
  if grad_clip:
    parts.append(optax.clip_by_global_norm(grad_clip))
  parts.append(optax.adamw(schedule, b1=b1, b2=b2, weight_decay=weight_decay, mask=mask))
  return optax.chain(*parts), schedule


def create_train_state(params, optimizer) -> TrainState:
  """A fresh state at step 0. The params are copied (float leaves as float32), so donating the state to a
  train step never deletes the caller's arrays."""
  params = jax.tree.map(lambda x: jnp.array(x, jnp.float32) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating)
                        else jnp.array(x), params)
  return TrainState(step=jnp.zeros((), jnp.int32), params=params, opt_state=optimizer.init(params),
                    ema_params=jax.tree.map(jnp.copy, params))


def ema_update(ema, params, decay):
  """ema <- decay * ema + (1 - decay) * params (leaf-wise). `decay` may be a traced scalar."""
  return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)


def ema_decay_at(decay: float, count, bias_correction: bool = True):
  """The decay the `count`-th update (1, 2, ...) applies, as a float32 scalar.

  Without bias correction it is `decay`: after t updates the EMA still holds decay^t of the
  initialisation (0.999^1000 = 37 %). With it, d_t = decay (1 - decay^(t-1)) / (1 - decay^t) (Adam's
  bias correction, applied to the running average itself): the EMA after t updates is then exactly
  sum_i decay^(t-i) params_i / sum_i decay^(t-i), the normalised exponential average of the
  parameters after each update, with no weight on the initialisation (d_1 = 0: the first update's
  parameters), and d_t -> decay as t grows."""
  if not bias_correction or decay == 0.0:
    return jnp.float32(decay)
  t = jnp.asarray(count, jnp.float32)
  log_d = jnp.log(jnp.float32(decay))
  # 1 - decay^n as -expm1(n log decay): exact for decay near 1, where 1 - decay**n loses digits
  return jnp.float32(decay) * (-jnp.expm1((t - 1.0) * log_d)) / (-jnp.expm1(t * log_d))
