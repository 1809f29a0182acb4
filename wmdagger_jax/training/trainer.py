"""The one fit loop of every trained model: the tokenizer, the world model (and the DMD-style
generator, a world model too) and the policy.

    result = fit(model, make_loss, batches, FitConfig.from_section(config.policy, "policy"),
                 rng=jax.random.key(seed), checkpoint_dir=out / "ckpt", params_dir=out / "params",
                 log=..., progress=...)

What it does, in order: a mesh over every device (parallel.make_mesh) and the check that the global
batch divides over it; the parameters (nnx.Param) of the initialised `model`; AdamW with warm-up +
cosine and global-norm clipping (training/state.py); the train state placed replicated; the jitted,
donated, NaN-guarded step with the EMA of the weights (training/steps.py); batches from `batches`
(data/loader.py's BatchIterator, sharded on the mesh's data axis, merged with `device_data`, arrays
placed on the devices once); the checkpoint manager (resume, fallback past damage, SIGTERM:
training/loop.py); the EMA weights saved to `params_dir`. A model's own module (training/tokenizer.py,
world_model.py, policy.py) builds the model, its loss and its batches, and writes its metadata: a
fourth model is one more such file.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Callable, Iterable

import jax
import numpy as np
from flax import nnx

from wmdagger_jax import parallel
from wmdagger_jax.data import loader
from wmdagger_jax.training import checkpoint, loop, params, state, steps


@dataclasses.dataclass(frozen=True)
class FitConfig:
  """The keys every training reads from its config section (tokenizer, world_model, policy): steps,
  the global batch, the optimiser's learning rate / warm-up steps / weight decay / gradient clip
  (global norm), the EMA's decay and bias correction, and steps between checkpoints (0: auto)."""

  name: str  # the config section, for messages ("policy.batch_size must be divisible ...")
  steps: int
  batch_size: int
  learning_rate: float
  warmup_steps: int
  weight_decay: float
  grad_clip: float
  ema_decay: float
  ema_bias_correction: bool
  checkpoint_every: int

  @classmethod
  def from_section(cls, section, name: str, **overrides) -> "FitConfig":
    """From a config section; a section without `grad_clip` (the tokenizer's) clips at 1.0."""
    kw = {f.name: section[f.name] for f in dataclasses.fields(cls) if f.name not in ("name", "grad_clip")}
    kw["grad_clip"] = section.get("grad_clip", 1.0)
    return cls(name=name, **{**kw, **overrides})

  def optimizer_key(self) -> tuple:
    """What the compiled step depends on besides the loss (the schedule, clip and EMA settings)."""
    return tuple(float(getattr(self, k)) for k in ("learning_rate", "steps", "warmup_steps", "weight_decay",
                                                   "grad_clip", "ema_decay", "ema_bias_correction"))


@dataclasses.dataclass
class FitResult:
  """state: the final TrainState (on the devices); graphdef; ema_params: the EMA weights on the host
  (the ones saved and used downstream); last_metrics: the last logged values ({} if none);
  num_params: parameter count."""

  state: Any
  graphdef: Any
  ema_params: Any
  last_metrics: dict
  num_params: int


_STEP_CACHE: dict = {}


def fit(model: nnx.Module, make_loss: Callable[[Any], Callable], batches: loader.BatchIterator, fc: FitConfig, *,
        rng, checkpoint_dir, params_dir=None, device_data: dict | None = None, step_key=None,
        log: Callable[[int, dict], None] | None = None, log_every: int = 50, progress: Callable | None = None,
        hooks: Iterable[tuple[int, Callable]] = (), meta: dict | None = None, mesh=None) -> FitResult:
  """Trains `model` for fc.steps steps (resuming from checkpoint_dir) and returns the FitResult.

  make_loss(graphdef) -> loss(params, batch, rng) -> (scalar, {name: scalar}). batches: host batches
  as a pure function of the step (`batches.batch(step)`, this process's share). device_data: arrays
  every batch also holds (replicated, placed once: the world model's whole latent set).
  step_key: a hashable description of the loss; given, the compiled step is shared by every fit
  with the same key, graphdef, FitConfig and mesh (the policies of a run differ only in their data:
  one compile for all). rng: the base key (the step folds its index in). log(step, values) gets
  every log_every-th step's metrics; hooks [(every, fn(step, state))] run during training; meta
  (JSON) goes into every checkpoint. params_dir: where the EMA weights are saved (None: not saved).
  """
  mesh = parallel.make_mesh() if mesh is None else mesh
  parallel.check_divisible(fc.batch_size, mesh, f"{fc.name}.batch_size")
  graphdef, init = nnx.split(model, nnx.Param)
  num_params = int(sum(np.prod(x.shape) for x in jax.tree.leaves(init)))
  optimizer, schedule = state.make_optimizer(fc.learning_rate, fc.steps, fc.warmup_steps, fc.weight_decay,
                                             fc.grad_clip)
  rep = parallel.replicated(mesh)
  train_state = jax.device_put(state.create_train_state(init, optimizer), rep)
  step_fn = _train_step(graphdef, make_loss, optimizer, schedule, fc, rep, mesh, step_key)
  placed = jax.device_put(device_data, rep) if device_data else {}

  def get_batch(step):
    batch = parallel.shard_batch(batches.batch(step), mesh)
    return {**batch, **placed} if placed else batch

  last: dict = {}

  def on_log(step, values):
    last.clear()
    last.update(values)
    if log is not None:
      log(step, values)

  # max_to_keep=2: a damaged latest falls back
  with checkpoint.Checkpointer(pathlib.Path(checkpoint_dir), max_to_keep=2) as ckpt:
    train_state = loop.train_loop(state=train_state, train_step=step_fn, get_batch=get_batch, num_steps=fc.steps,
                                  rng=rng, checkpointer=ckpt, checkpoint_every=fc.checkpoint_every, log=on_log,
                                  log_every=log_every, hooks=hooks, progress=progress, meta=meta)
  ema = jax.device_get(train_state.ema_params)
  if params_dir is not None:
    params.save_params(params_dir, ema)  # every process (orbax coordinates)
  return FitResult(train_state, graphdef, ema, dict(last), num_params)


def _train_step(graphdef, make_loss, optimizer, schedule, fc: FitConfig, rep, mesh, step_key):
  """The jitted train step; cached by (step_key, graphdef, optimizer settings, mesh) when step_key is
  given (each compile of the tiny policy step costs seconds to tens of seconds of CPU)."""
  def build():
    return steps.make_train_step(make_loss(graphdef), optimizer, ema_decay=fc.ema_decay,
                                 ema_bias_correction=fc.ema_bias_correction, schedule=schedule, state_sharding=rep)
  if step_key is None:
    return build()
  key = (step_key, graphdef, fc.optimizer_key(), mesh, rep)
  if key not in _STEP_CACHE:
    if len(_STEP_CACHE) >= 8:
      _STEP_CACHE.clear()
    _STEP_CACHE[key] = build()
  return _STEP_CACHE[key]


def host_batches(arrays, batch_size: int, *, seed: int, sampling: str = "epochs",
                 stream: tuple[int, ...] = ()) -> loader.BatchIterator:
  """The batch source of a fit: `arrays` ({name: [N, ...]}) sampled as `sampling` (data/loader.py),
  this process's contiguous share of every global batch, no prefetch thread (the gather is one
  fancy-index a step)."""
  return loader.BatchIterator(arrays, batch_size, seed=seed, process_index=jax.process_index(),
                              process_count=jax.process_count(), prefetch=0, sampling=sampling, stream=stream)
