"""orbax CheckpointManager around a TrainState (or any pytree) plus a JSON metadata item.

Layout: <directory>/<step>/{state, meta}. Saves are asynchronous (call `wait()` before reading files
or exiting; `close()` waits). Restores go onto the shardings of an example/abstract state, so a
replicated state comes back replicated on the current mesh.
"""

from __future__ import annotations

import pathlib

import jax
import orbax.checkpoint as ocp


def abstract_like(tree):
  """ShapeDtypeStructs (with shardings) of a concrete pytree: the restore target."""
  def one(x):
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
  return jax.tree.map(one, tree)


class Checkpointer:
  def __init__(self, directory, *, max_to_keep: int = 2, save_interval_steps: int = 1):
    self.directory = pathlib.Path(directory).absolute()
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, save_interval_steps=save_interval_steps,
                                           create=True)
    self._mgr = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))

  def latest_step(self) -> int | None:
    return self._mgr.latest_step()

  def all_steps(self) -> list[int]:
    return list(self._mgr.all_steps())

  def save(self, step: int, state, meta: dict | None = None, *, force: bool = False) -> bool:
    """Saves at `step` (skipped unless step is a multiple of save_interval_steps, or force)."""
    return self._mgr.save(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta or {})), force=force)

  def restore(self, state_like, step: int | None = None):
    """Returns (state, meta) of `step` (default: latest), with the structure/shardings of state_like."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    out = self._mgr.restore(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_like(state_like)), meta=ocp.args.JsonRestore()))
    return out["state"], dict(out["meta"] or {})

  def wait(self) -> None:
    self._mgr.wait_until_finished()

  def close(self) -> None:
    self._mgr.wait_until_finished()
    self._mgr.close()
