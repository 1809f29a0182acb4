"""Host-side batching: shuffled, deterministic, resumable, sharded per host, prefetched. The one batch
source of every training (training/trainer.py).

Two samplings of the rows of global batch k:
  "epochs" (default): k belongs to epoch e = k // steps_per_epoch; epoch e's order is
      `np.random.default_rng([seed, e]).permutation(N)` (identity without shuffle) and global batch k
      holds rows order[j*B : (j+1)*B], j = k % steps_per_epoch (the policy's);
  "draws": B rows drawn uniformly with replacement, `np.random.default_rng([seed, *stream,
      k]).integers(0, N, B)`, no epochs (the tokenizer's, stream (); the world model's, stream (1,)).
Host i of P takes the contiguous slice
[i*B/P, (i+1)*B/P) of every global batch, which is what `jax.make_array_from_process_local_data`
(parallel.shard_batch) expects. Because a batch is a pure function of (seed, step), resuming
from a checkpoint at step k is `BatchIterator(..., start_step=k)`: no state to save.

A background thread gathers `prefetch` batches ahead into a bounded queue, so the device does not
wait on numpy fancy-indexing. (grain is not used: the samples are in-memory arrays or LazyGather
index grids, the work per batch is one gather that releases the GIL, and determinism/resume are
the index arithmetic above; grain's worker processes would copy the arrays for no gain.)
"""

from __future__ import annotations

import queue
import threading
import weakref
from typing import Any, Iterator

import numpy as np


class BatchIterator:
  """Yields dicts of numpy arrays [batch_size // process_count, ...] (this host's shard).

  arrays: {name: array-like [N, ...]} indexable by an integer array (np.ndarray or LazyGather).
  batch_size: the GLOBAL batch size (divisible by process_count).
  num_epochs: None = forever; else stops after that many epochs.
  drop_remainder=False (one process only) yields a last smaller batch per epoch.
  sampling: "epochs" or "draws" (module docstring); stream: the draws' extra seed words.
  """

  def __init__(self, arrays: dict[str, Any], batch_size: int, *, seed: int, shuffle: bool = True,
               drop_remainder: bool = True, process_index: int = 0, process_count: int = 1,
               prefetch: int = 2, start_step: int = 0, num_epochs: int | None = None,
               sampling: str = "epochs", stream: tuple[int, ...] = ()):
    if not arrays:
      raise ValueError("arrays must hold at least one array")
    sizes = {k: len(v) for k, v in arrays.items()}
    if len(set(sizes.values())) != 1:
      raise ValueError(f"arrays must share their leading size, got {sizes}")
    self.n = next(iter(sizes.values()))
    if batch_size < 1 or batch_size % process_count:
      raise ValueError(f"batch_size ({batch_size}) must be positive and divisible by process_count "
                       f"({process_count})")
    if not 0 <= process_index < process_count:
      raise ValueError(f"process_index must be in [0, {process_count}), got {process_index}")
    if not drop_remainder and process_count > 1:
      raise ValueError("drop_remainder=False needs process_count == 1 (hosts must get equal shards)")
    if sampling not in ("epochs", "draws"):
      raise ValueError(f"sampling={sampling!r}; expected 'epochs' or 'draws'")
    if sampling == "draws" and (num_epochs is not None or not drop_remainder):
      raise ValueError("sampling='draws' has no epochs: num_epochs must be None and drop_remainder True")
    if sampling == "epochs" and drop_remainder and self.n < batch_size:
      raise ValueError(f"{self.n} samples cannot fill one batch of {batch_size} (drop_remainder=True)")
    if prefetch < 0 or start_step < 0:
      raise ValueError(f"prefetch and start_step must be >= 0, got {prefetch}, {start_step}")
    self.arrays, self.batch_size, self.seed, self.shuffle = arrays, batch_size, seed, shuffle
    self.drop_remainder, self.num_epochs = drop_remainder, num_epochs
    self.sampling, self.stream = sampling, tuple(int(x) for x in stream)
    self.process_index, self.process_count = process_index, process_count
    self.local_batch = batch_size // process_count
    self.steps_per_epoch = max(1, self.n // batch_size) if drop_remainder else -(-self.n // batch_size)
    self.step = start_step  # the global step of the next batch yielded
    self.prefetch = prefetch
    self._queue: queue.Queue | None = None
    self._stop = threading.Event()
    self._thread: threading.Thread | None = None

  def __len__(self) -> int:
    """Batches left (raises TypeError when iterating forever)."""
    if self.num_epochs is None:
      raise TypeError("an endless BatchIterator has no length")
    return max(self.num_epochs * self.steps_per_epoch - self.step, 0)

  def order(self, epoch: int) -> np.ndarray:
    """Row order of one epoch  # [N]"""
    if not self.shuffle:
      return np.arange(self.n)
    return np.random.default_rng([self.seed, epoch]).permutation(self.n)

  def global_indices(self, step: int) -> np.ndarray:
    """Rows of global batch `step`  # [batch_size] (fewer in a last batch without drop_remainder)"""
    if self.sampling == "draws":
      return np.random.default_rng([self.seed, *self.stream, step]).integers(0, self.n, self.batch_size)
    epoch, j = divmod(step, self.steps_per_epoch)
    return self.order(epoch)[j * self.batch_size:(j + 1) * self.batch_size]

  def indices(self, step: int) -> np.ndarray:
    """Rows of this host's shard of global batch `step`  # [batch_size // process_count]"""
    rows = self.global_indices(step)
    per = len(rows) // self.process_count if self.drop_remainder else len(rows)
    return rows[self.process_index * per:(self.process_index + 1) * per]

  def batch(self, step: int) -> dict[str, np.ndarray]:
    idx = self.indices(step)
    return {k: np.asarray(v[idx]) for k, v in self.arrays.items()}

  def _done(self, step: int) -> bool:
    return self.num_epochs is not None and step >= self.num_epochs * self.steps_per_epoch

  @staticmethod
  def _produce(ref: "weakref.ref[BatchIterator]", q: queue.Queue, stop: threading.Event, step: int) -> None:
    """Producer loop. Holds the iterator only through a weak reference between batches, so an
    abandoned iterator is garbage-collected (and its __del__ stops this thread)."""
    try:
      while not stop.is_set():
        it = ref()
        if it is None:
          return
        if it._done(step):
          q.put((None, None))
          return
        item = (step, it.batch(step))
        del it
        while not stop.is_set() and ref() is not None:
          try:
            q.put(item, timeout=0.1)
            break
          except queue.Full:
            continue
        step += 1
    except BaseException as e:  # surfaces in the consumer
      q.put((None, e))

  def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    if self.prefetch == 0:
      if self._done(self.step):
        raise StopIteration
      out = self.batch(self.step)
      self.step += 1
      return out
    if self._thread is None:
      self._queue = queue.Queue(maxsize=self.prefetch)
      self._thread = threading.Thread(target=BatchIterator._produce, daemon=True, name="BatchIterator.prefetch",
                                      args=(weakref.ref(self), self._queue, self._stop, self.step))
      self._thread.start()
    step, item = self._queue.get()
    if step is None:
      self.close()
      if isinstance(item, BaseException):
        raise item
      raise StopIteration
    self.step = step + 1
    return item

  def close(self) -> None:
    """Stops the prefetch thread (also on garbage collection / context exit)."""
    self._stop.set()
    if self._thread is not None and self._thread is not threading.current_thread():
      self._thread.join(timeout=5)
    self._thread = None

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def __del__(self):
    try:
      self.close()
    except Exception:
      pass
