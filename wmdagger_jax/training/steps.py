"""One jitted train step: value_and_grad, optimiser update, EMA, NaN guard.

`loss_fn(params, batch, rng) -> (scalar loss, {name: scalar})` is any pure function. The step's rng is
`fold_in(base_rng, state.step)`, so a resumed run draws the same noise at the same step.

NaN guard: if the loss or the gradient norm is not finite, the returned state is the input state
unchanged (step not advanced) and metrics["finite"] is 0; the loop stops on it, keeping the last good
checkpoint.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

from wmdagger_jax.training.state import TrainState, ema_decay_at, ema_update


def make_train_step(loss_fn: Callable, optimizer, *, ema_decay: float = 0.999, ema_bias_correction: bool = False,
                    schedule=None, state_sharding=None, donate: bool = True):
  """Returns jitted `step(state, batch, base_rng) -> (state, metrics)`.

  ema_bias_correction: the EMA's decay at update t is state.ema_decay_at(ema_decay, t) (no weight on
  the initialisation) instead of the constant ema_decay; the configs turn it on.

  state_sharding: optional sharding (e.g. parallel.replicated(mesh)) for the output state, so that
  parameters stay replicated while the batch is sharded on the data axis. Buffers of `state` are
  donated (don't reuse the state you pass in).
  """

  def step(state: TrainState, batch, base_rng):
    rng = jax.random.fold_in(base_rng, state.step)
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, rng)
    grad_norm = optax.global_norm(grads)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new = TrainState(step=state.step + 1, params=params, opt_state=opt_state,
                     ema_params=ema_update(state.ema_params, params,
                                           ema_decay_at(ema_decay, state.step + 1, ema_bias_correction)))
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, state)
    metrics = dict(metrics, loss=loss, grad_norm=grad_norm, finite=finite.astype(jnp.float32))
    if schedule is not None:
      metrics["lr"] = schedule(state.step)
    return new, metrics

  kwargs = {}
  if state_sharding is not None:
    kwargs["out_shardings"] = (state_sharding, state_sharding)
  return jax.jit(step, donate_argnums=(0,) if donate else (), **kwargs)
