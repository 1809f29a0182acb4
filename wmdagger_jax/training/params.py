"""Parameters of every trained model: built in one compiled program, saved and restored with orbax.

    model = init_module(lambda: VAE(spec, rngs=nnx.Rngs(seed)))   # initialised, one XLA compile
    save_params(out_dir / "params", ema_params)                    # an orbax StandardCheckpointer folder
    params = load_params(out_dir / "params", like)                 # onto like's structure (and shardings)
    meta = read_meta(stage_dir, "tokenizer.json", "tokenizer")     # a trained model's metadata JSON
"""

from __future__ import annotations

import json
import pathlib
from typing import Callable

import jax
import orbax.checkpoint as ocp
from flax import nnx

from wmdagger_jax.training import checkpoint


def init_module(ctor: Callable[[], nnx.Module]) -> nnx.Module:
  """`ctor()` (an nnx.Module built with its rngs) initialised in ONE jitted program.

  Built eagerly, every parameter shape's initializer (truncated normal: erfinv) is a separate XLA
  compile; one program, compiled at XLA's optimisation level 0 on CPU (its run time is negligible),
  gives the same values (same keys, same ops) for one compile (BENCHMARKS.md: the tiny VAE's
  initialisation)."""
  graphdef, _ = nnx.split(nnx.eval_shape(ctor))
  options = {"xla_backend_optimization_level": 0} if jax.default_backend() == "cpu" else None
  on = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])  # where eager init puts it (multi-host too)
  state = jax.jit(lambda: nnx.split(ctor())[1], out_shardings=on, compiler_options=options)()
  return nnx.merge(graphdef, state)


def abstract_module(ctor: Callable[[], nnx.Module]) -> nnx.Module:
  """`ctor()`'s structure only (ShapeDtypeStruct leaves, no initializer runs): a restore target."""
  return nnx.eval_shape(ctor)


def save_params(path, params) -> None:
  """Writes a params pytree (e.g. an nnx.State) to the folder `path` (replaced if it exists); every
  process of a multi-host run calls it (orbax coordinates the write)."""
  path = pathlib.Path(path).absolute()
  with ocp.StandardCheckpointer() as ck:
    ck.save(path, params, force=True)


def load_params(path, params_like):
  """Restores a params pytree saved by save_params onto the structure (and shardings, where
  params_like has them) of params_like; FileNotFoundError naming `path` when nothing is there."""
  path = pathlib.Path(path).absolute()
  if not path.exists():
    raise FileNotFoundError(f"no parameters at {path}")
  with ocp.StandardCheckpointer() as ck:
    return ck.restore(path, checkpoint.abstract_like(params_like))


def read_meta(stage_dir, meta_file: str, stage: str) -> dict:
  """The metadata JSON `meta_file` a training wrote beside its params/ in stage_dir;
  FileNotFoundError naming the file and the stage to run when it is not there."""
  meta_path = pathlib.Path(stage_dir) / meta_file
  if not meta_path.exists():
    raise FileNotFoundError(f"{meta_path} does not exist: run the {stage} stage first")
  return json.loads(meta_path.read_text())
