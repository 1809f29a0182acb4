"""The training loop shared by every trained stage.

    state = train_loop(state=state, train_step=step, get_batch=lambda s: ..., num_steps=N, rng=rng,
                       checkpointer=ckpt, checkpoint_every=K, log=lambda s, m: ..., log_every=L,
                       hooks=[(every, fn(step, state))], progress=ctx.progress)

Resume: if the checkpointer holds a checkpoint, the state is restored from the newest one that
restores (a damaged newer one is set aside with a warning: checkpoint.py) and the loop continues at
its step; `get_batch(step)` must be a pure function of the step (a deterministic sampler) so the data
order is the same as an uninterrupted run. Checkpoints are written every `checkpoint_every` steps
(0: ceil(num_steps / AUTO_CHECKPOINTS), several per training) and at the end. Metrics are fetched one
step late (the host never waits for the device except at logging/checkpoint steps). A non-finite loss
or gradient stops the run with NonFiniteError; the state of that step is not applied (see steps.py)
and no checkpoint is written after it, so the last good checkpoint stays the latest.

Stop signals: while the loop runs, SIGTERM (SLURM and Kubernetes send it before killing a job) and
SIGINT (Ctrl-C) do not kill the process: the step in flight finishes, its state is checkpointed and
TrainingInterrupted is raised (the CLI exits non-zero with its message); re-running resumes from that
checkpoint. A second signal acts as it did before the loop (the process stops at once). With several
processes they agree on stopping every SIGNAL_SYNC_EVERY steps (one tiny host collective), so all of
them checkpoint the same step. Handlers are only installed from the main thread.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from typing import Callable, Iterable

import jax
import numpy as np

AUTO_CHECKPOINTS = 5
SIGNAL_SYNC_EVERY = 10
log_ = logging.getLogger(__name__)


class NonFiniteError(RuntimeError):
  """The loss or gradient norm became NaN/inf; the message says at which step."""


class TrainingInterrupted(RuntimeError):
  """SIGTERM/SIGINT arrived during training; the step in flight finished and was checkpointed.

  signum: the signal; step: the step checkpointed (updates applied); directory: where (None without
  a checkpointer, when the progress is lost)."""

  def __init__(self, signum: int, step: int, directory=None):
    self.signum, self.step, self.directory = int(signum), int(step), directory
    where = (f"its checkpoint is in {directory}; re-run the same command to resume from step {step}"
             if directory is not None else "no checkpointer was given, so the progress is lost")
    super().__init__(f"{signal.Signals(self.signum).name} received: training stopped after step {step}; {where}")


def checkpoint_interval(checkpoint_every: int, num_steps: int) -> int:
  """Steps between checkpoints: checkpoint_every, or for checkpoint_every <= 0 (the configs' default)
  ceil(num_steps / AUTO_CHECKPOINTS)."""
  if checkpoint_every > 0:
    return int(checkpoint_every)
  return max(1, -(-int(num_steps) // AUTO_CHECKPOINTS))


class _StopSignals:
  """Inside the block, SIGTERM and SIGINT set `signum` instead of stopping the process; the first one
  puts the previous handlers back, so a second signal acts as before."""

  SIGNALS = (signal.SIGTERM, signal.SIGINT)

  def __enter__(self):
    self.signum, self._old = None, {}
    if threading.current_thread() is threading.main_thread():
      for s in self.SIGNALS:
        self._old[s] = signal.getsignal(s)
        signal.signal(s, self._handle)
    return self

  def _handle(self, signum, frame):
    self.signum = signum
    log_.warning("%s received: finishing the current training step, then checkpointing and stopping "
                 "(send it again to stop at once)", signal.Signals(signum).name)
    self._restore()

  def _restore(self):
    for s, h in self._old.items():
      signal.signal(s, h if h is not None else signal.SIG_DFL)
    self._old = {}

  def __exit__(self, *exc):
    self._restore()

  def agreed(self, step: int, *, final: bool = False) -> int | None:
    """The signal to stop on after `step`, the same on every process (None: go on)."""
    if jax.process_count() == 1:
      return self.signum
    if step % SIGNAL_SYNC_EVERY and not final:
      return None
    from jax.experimental import multihost_utils
    flags = multihost_utils.process_allgather(np.int32(self.signum or 0))
    return int(np.max(flags)) or None


def train_loop(*, state, train_step: Callable, get_batch: Callable[[int], object], num_steps: int, rng,
               checkpointer=None, checkpoint_every: int = 0, log: Callable | None = None, log_every: int = 50,
               hooks: Iterable[tuple[int, Callable]] = (), progress: Callable | None = None,
               meta: dict | None = None):
  """Runs until state.step == num_steps; returns the final state (also checkpointed).
  Raises TrainingInterrupted on SIGTERM/SIGINT, NonFiniteError on a non-finite loss (module docstring)."""
  start = 0
  every = checkpoint_interval(checkpoint_every, num_steps)
  if checkpointer is not None and checkpointer.all_steps():
    restored, _, _ = checkpointer.restore_latest_good(state)
    if restored is None:
      log_.warning("no checkpoint in %s restores: training starts again from step 0", checkpointer.directory)
    else:
      state = restored
      start = int(jax.device_get(state.step))
  if start >= num_steps:
    return state
  hooks = list(hooks)
  bar = progress(total=num_steps, initial=start, desc="train") if progress is not None else None
  pending = None  # (step, metrics on device) of the previous step
  t0, steps_timed = time.time(), 0
  directory = getattr(checkpointer, "directory", None)
  try:
    with _StopSignals() as stop:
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
        for every_hook, fn in hooks:
          if done % every_hook == 0 and done < num_steps:
            fn(done, state)
        signum = stop.agreed(done)
        if checkpointer is not None and ((done % every == 0 and done < num_steps) or signum):
          _check(pending, log, log_every, t0, steps_timed, force=True)  # never checkpoint a bad state
          pending = None
          checkpointer.save(done, state, meta, force=True)
        if signum:
          if checkpointer is not None:
            checkpointer.wait()
          raise TrainingInterrupted(signum, done, directory)
      if pending is not None:
        _check(pending, log, log_every, t0, steps_timed, force=True)
      if checkpointer is not None:
        checkpointer.save(num_steps, state, meta, force=True)
        checkpointer.wait()
      signum = stop.agreed(num_steps, final=True)
      if signum:  # arrived during the last save: training is complete, the process still stops
        raise TrainingInterrupted(signum, num_steps, directory)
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
