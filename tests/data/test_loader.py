"""BatchIterator: per-host shards, ordering, determinism, resume, prefetch."""

import time

import numpy as np
import pytest

from wmdagger_jax.data.loader import BatchIterator
from wmdagger_jax.data.windows import LazyGather


def arrays(n=23):
  return {"x": np.arange(n) * 10, "y": np.arange(n * 2, dtype=np.float32).reshape(n, 2)}


def take(it, k):
  return [next(it) for _ in range(k)]


def test_epochs_are_permutations_and_drop_remainder():
  it = BatchIterator(arrays(), 5, seed=0, prefetch=0, num_epochs=3)
  assert it.steps_per_epoch == 4 and len(it) == 12
  batches = list(it)
  assert len(batches) == 12
  for e in range(3):
    rows = np.concatenate([b["x"] for b in batches[4 * e:4 * e + 4]]) // 10
    assert len(set(rows.tolist())) == 20  # 20 distinct rows of 23; 3 dropped
    np.testing.assert_array_equal(rows, np.random.default_rng([0, e]).permutation(23)[:20])
  for b in batches:
    np.testing.assert_array_equal(b["y"][:, 0], b["x"] // 10 * 2)  # fields stay aligned
  assert not np.array_equal(batches[0]["x"], batches[4]["x"])  # epochs differ


def test_no_shuffle_no_drop():
  got = list(BatchIterator(arrays(7), 3, seed=0, shuffle=False, drop_remainder=False, prefetch=0, num_epochs=1))
  assert [b["x"].tolist() for b in got] == [[0, 10, 20], [30, 40, 50], [60]]


def test_hosts_get_disjoint_slices_of_the_global_batch():
  ref = take(BatchIterator(arrays(), 6, seed=4, prefetch=0), 7)
  shards = [take(BatchIterator(arrays(), 6, seed=4, process_index=i, process_count=3, prefetch=1), 7) for i in range(3)]
  for k in range(7):
    assert all(len(s[k]["x"]) == 2 for s in shards)
    np.testing.assert_array_equal(np.concatenate([s[k]["x"] for s in shards]), ref[k]["x"])


def test_deterministic_and_resumable():
  a = take(BatchIterator(arrays(), 4, seed=7, prefetch=2), 13)
  b = take(BatchIterator(arrays(), 4, seed=7, prefetch=0), 13)
  c = take(BatchIterator(arrays(), 4, seed=7, prefetch=3, start_step=9), 4)
  d = take(BatchIterator(arrays(), 4, seed=8, prefetch=0), 13)
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x["x"], y["x"])
  for x, y in zip(a[9:], c):
    np.testing.assert_array_equal(x["x"], y["x"])
  assert any(not np.array_equal(x["x"], y["x"]) for x, y in zip(a, d))
  it = BatchIterator(arrays(), 4, seed=7, start_step=9)
  next(it)
  assert it.step == 10  # what a checkpoint stores to resume
  it.close()


def test_prefetch_runs_ahead_in_a_thread():
  calls = []

  class Slow:
    def __len__(self):
      return 40

    def __getitem__(self, idx):
      calls.append(time.perf_counter())
      time.sleep(0.02)
      return np.asarray(idx)

  with BatchIterator({"i": Slow()}, 4, seed=0, prefetch=3) as it:
    next(it)
    time.sleep(0.3)
    assert len(calls) == 1 + 3 + 1  # the yielded one, a full queue of 3, one blocked on put
    thread = it._thread
  assert not thread.is_alive()  # closed on context exit
  it = BatchIterator({"i": Slow()}, 4, seed=0, prefetch=2)
  next(it)
  thread = it._thread
  del it  # abandoned: garbage-collected, its thread stops
  thread.join(timeout=2)
  assert not thread.is_alive()


def test_errors_surface_and_bad_arguments():
  class Broken:
    def __len__(self):
      return 8

    def __getitem__(self, idx):
      raise RuntimeError("disk gone")

  with pytest.raises(RuntimeError, match="disk gone"):
    next(BatchIterator({"b": Broken()}, 4, seed=0, prefetch=2))
  with pytest.raises(ValueError, match="divisible by process_count"):
    BatchIterator(arrays(), 5, seed=0, process_count=2)
  with pytest.raises(ValueError, match="leading size"):
    BatchIterator({"a": np.zeros(3), "b": np.zeros(4)}, 1, seed=0)
  with pytest.raises(ValueError, match="cannot fill one batch"):
    BatchIterator(arrays(3), 4, seed=0)


def test_lazy_gather_arrays():
  flat = np.arange(50).reshape(25, 2)
  grid = np.random.default_rng(0).integers(0, 25, (12, 3))
  it = BatchIterator({"w": LazyGather(flat, grid), "g": grid}, 4, seed=1, prefetch=1)
  for b in take(it, 5):
    np.testing.assert_array_equal(b["w"], flat[b["g"]])
  it.close()


def test_draws_are_the_seeded_integers_split_over_hosts():
  """sampling="draws" (the tokenizer's and world model's): global batch k is
  default_rng([seed, *stream, k]).integers(0, N, B), with replacement and no epochs; host i of P
  takes its contiguous slice; fewer rows than a batch is fine."""
  data = arrays(5)
  it = BatchIterator(data, 8, seed=3, prefetch=0, sampling="draws", stream=(1,))
  for k in (0, 1, 7):
    rows = np.random.default_rng([3, 1, k]).integers(0, 5, 8)
    np.testing.assert_array_equal(it.batch(k)["x"], rows * 10)
  plain = BatchIterator(data, 8, seed=3, prefetch=0, sampling="draws")
  np.testing.assert_array_equal(plain.global_indices(2), np.random.default_rng([3, 2]).integers(0, 5, 8))
  halves = [BatchIterator(data, 8, seed=3, prefetch=0, sampling="draws", stream=(1,), process_index=i,
                          process_count=2).batch(4)["x"] for i in range(2)]
  np.testing.assert_array_equal(np.concatenate(halves), it.batch(4)["x"])
  with pytest.raises(ValueError, match="no epochs"):
    BatchIterator(data, 8, seed=3, sampling="draws", num_epochs=1)
  with pytest.raises(ValueError, match="sampling"):
    BatchIterator(data, 8, seed=3, sampling="bootstrap")
