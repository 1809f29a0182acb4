"""orbax CheckpointManager around a TrainState (or any pytree) plus a JSON metadata item.

Layout: <directory>/<step>/{state, meta}. Saves are asynchronous (call `wait()` before reading files
or exiting; `close()` waits). Restores go onto the shardings of an example/abstract state, so a
replicated state comes back replicated on the current mesh.

Damage: `restore_latest_good` restores the newest checkpoint that restores; each newer one that does
not (truncated, deleted or garbled files) is moved to <directory>.damaged/<step>[.<n>] with a warning,
so the step can be saved again and the files can still be inspected. Unfinished saves (a killed
writer's `*.orbax-checkpoint-tmp*` folders) are never listed, and are removed when a Checkpointer opens.
Disk full: a save that runs out of space raises CheckpointWriteError, one line naming the directory
(orbax's own per-thread tracebacks of that error are not logged).
"""

from __future__ import annotations

import errno
import logging
import os
import pathlib

import jax
import orbax.checkpoint as ocp

from wmdagger_jax import parallel

log = logging.getLogger(__name__)
_DISK_FULL = ("No space left on device", "os_error_code='28'")


class CheckpointWriteError(OSError):
  """A checkpoint could not be written (disk full); the message names the directory and the step."""


def abstract_like(tree):
  """ShapeDtypeStructs (with shardings) of a concrete pytree: the restore target."""
  def one(x):
    sharding = getattr(x, "sharding", None)
    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
  return jax.tree.map(one, tree)


def _is_disk_full(e: BaseException) -> bool:
  return (isinstance(e, OSError) and e.errno == errno.ENOSPC) or any(s in str(e) for s in _DISK_FULL)


class _DropDiskFullTracebacks(logging.Filter):
  """orbax logs every failing save thread's traceback, and asyncio each of its unretrieved write
  tasks' (563 lines for the tiny tokenizer's first checkpoint on a full disk); the error itself
  reaches the caller as CheckpointWriteError, so those records are dropped."""

  def filter(self, record: logging.LogRecord) -> bool:
    exc = record.exc_info[1] if record.exc_info else None
    return not (exc is not None and _is_disk_full(exc))


_FILTER = _DropDiskFullTracebacks()


class Checkpointer:
  def __init__(self, directory, *, max_to_keep: int = 2, save_interval_steps: int = 1):
    self.directory = pathlib.Path(directory).absolute()
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, save_interval_steps=save_interval_steps,
                                           create=True, cleanup_tmp_directories=True)
    self._mgr = ocp.CheckpointManager(self.directory, options=options, item_names=("state", "meta"))
    for name in ("absl", "orbax", "asyncio"):
      if _FILTER not in logging.getLogger(name).filters:
        logging.getLogger(name).addFilter(_FILTER)
    self._saving = None

  def latest_step(self) -> int | None:
    return self._mgr.latest_step()

  def all_steps(self) -> list[int]:
    return list(self._mgr.all_steps())

  def _disk_full(self, step, e) -> CheckpointWriteError:
    last = self._mgr.latest_step()
    resume = f"resumes from step {last}, the last complete checkpoint" if last is not None else "starts again"
    return CheckpointWriteError(
        errno.ENOSPC, f"no space left on device writing the checkpoint of step {step} to {self.directory}: "
        f"free space there (or move --workdir to a larger disk) and re-run; training {resume}")

  def save(self, step: int, state, meta: dict | None = None, *, force: bool = False) -> bool:
    """Saves at `step` (skipped unless step is a multiple of save_interval_steps, or force).
    CheckpointWriteError when the disk is full (this save's or the previous asynchronous one's)."""
    try:
      out = self._mgr.save(int(step), args=ocp.args.Composite(
          state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta or {})), force=force)
    except Exception as e:
      if _is_disk_full(e):
        raise self._disk_full(self._saving or step, e) from None
      raise
    self._saving = int(step)
    return out

  def restore(self, state_like, step: int | None = None):
    """Returns (state, meta) of `step` (default: latest), with the structure/shardings of state_like."""
    step = self.latest_step() if step is None else step
    if step is None:
      raise FileNotFoundError(f"no checkpoint in {self.directory}")
    out = self._mgr.restore(int(step), args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_like(state_like)), meta=ocp.args.JsonRestore()))
    return out["state"], dict(out["meta"] or {})

  def restore_latest_good(self, state_like):
    """(state, meta, step) of the newest checkpoint that restores, or (None, None, None) when there
    is none; each newer one that fails is set aside (module docstring) with a warning."""
    for step in sorted(self.all_steps(), reverse=True):
      try:
        state, meta = self.restore(state_like, step)
        return state, meta, step
      except Exception as e:  # damage shows as ValueError, KeyError, FileNotFoundError, JSONDecodeError...
        where = self._set_aside(step)
        log.warning("checkpoint step %d in %s does not restore (%s: %s); moved to %s, falling back to the "
                    "previous one", step, self.directory, type(e).__name__, str(e)[:300], where)
    return None, None, None

  def _set_aside(self, step: int) -> pathlib.Path:
    aside = self.directory.with_name(self.directory.name + ".damaged")
    dst = aside / str(step)
    if jax.process_index() == 0:
      aside.mkdir(parents=True, exist_ok=True)
      n = 1
      while dst.exists():
        dst, n = aside / f"{step}.{n}", n + 1
      os.replace(self.directory / str(step), dst)
    parallel.sync_processes(f"checkpoint_set_aside_{step}")
    self._mgr.reload()
    return dst

  def wait(self) -> None:
    try:
      self._mgr.wait_until_finished()
    except Exception as e:
      if _is_disk_full(e):
        raise self._disk_full(self._saving, e) from None
      raise

  def __enter__(self) -> "Checkpointer":
    return self

  def __exit__(self, *exc) -> None:
    self.close()

  def close(self) -> None:
    try:
      self.wait()
    finally:
      try:
        self._mgr.close()
      except Exception as e:  # the disk-full error already raised by wait()
        if not _is_disk_full(e):
          raise
