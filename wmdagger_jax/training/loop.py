"""The training loop shared by every trained stage.

    state = train_loop(state=state, train_step=step, get_batch=lambda s: ..., num_steps=N, rng=rng,
                       checkpointer=ckpt, checkpoint_every=K, log=lambda s, m: ..., log_every=L,
                       hooks=[(every, fn(step, state))], progress=ctx.progress)

Resume: if the checkpointer holds a checkpoint, the state is restored from the latest one and the
loop continues at its step; `get_batch(step)` must be a pure function of the step (a deterministic
sampler) so the data order is the same as an uninterrupted run. Metrics are fetched one step late (the
host never waits for the device except at logging/checkpoint steps). A non-finite loss or gradient
stops the run with NonFiniteError; the state of that step is not applied (see steps.py) and no
checkpoint is written after it, so the last good checkpoint stays the latest.
"""

from __future__ import annotations

import time
from typing import Callable, Iterable

import jax
import numpy as np


class NonFiniteError(RuntimeError):
  """The loss or gradient norm became NaN/inf; the message says at which step."""


def train_loop(*, state, train_step: Callable, get_batch: Callable[[int], object], num_steps: int, rng,
               checkpointer=None, checkpoint_every: int = 1000, log: Callable | None = None, log_every: int = 50,
               hooks: Iterable[tuple[int, Callable]] = (), progress: Callable | None = None,
               meta: dict | None = None):
  """Runs until state.step == num_steps; returns the final state (also checkpointed)."""
  start = 0
  if checkpointer is not None and checkpointer.latest_step() is not None:
    state, _ = checkpointer.restore(state)
    start = int(jax.device_get(state.step))
  if start >= num_steps:
    return state
  hooks = list(hooks)
  bar = progress(total=num_steps, initial=start, desc="train") if progress is not None else None
  pending = None  # (step, metrics on device) of the previous step
  t0, steps_timed = time.time(), 0
  try:
    for step in range(start, num_steps):
      batch = get_batch(step)
      state, metrics = train_step(state, batch, rng)
      if pending is not None:
        _check(pending, log, log_every, t0, steps_timed)
      pending = (step, metrics)
      steps_timed += 1
      done = step + 1
      if bar is not None:
        bar.update(1)
      for every, fn in hooks:
        if done % every == 0 and done < num_steps:
          fn(done, state)
      if checkpointer is not None and done % checkpoint_every == 0 and done < num_steps:
        _check(pending, log, log_every, t0, steps_timed, force=True)  # never checkpoint a bad state
        pending = None
        checkpointer.save(done, state, meta, force=True)
    if pending is not None:
      _check(pending, log, log_every, t0, steps_timed, force=True)
    if checkpointer is not None:
      checkpointer.save(num_steps, state, meta, force=True)
      checkpointer.wait()
  finally:
    if bar is not None:
      bar.close()
  return state


def _check(pending, log, log_every, t0, steps_timed, force=False):
  step, metrics = pending
  finite = float(jax.device_get(metrics["finite"]))
  if finite < 0.5:
    values = {k: float(np.asarray(jax.device_get(v))) for k, v in metrics.items()}
    raise NonFiniteError(f"non-finite loss or gradient at step {step}: {values}; stopped, the last good "
                         f"checkpoint is kept (lower the learning rate or check the data)")
  if log is not None and ((step + 1) % log_every == 0 or force):
    values = {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}
    values["steps_per_s"] = steps_timed / max(time.time() - t0, 1e-9)
    log(step + 1, values)
