"""parallel: which environments start multi-process JAX (JAX's own variables, the launchers', clusters
JAX detects), and the mesh that jax.make_mesh builds. The 2-process run itself is tests/test_multihost.py
(slow); the 4-device sharded training step is tests/training/test_training.py."""

import os

import jax
import pytest

from wmdagger_jax import parallel


@pytest.mark.parametrize("env,expected", [
    ({}, None),
    ({"SLURM_NTASKS": "1", "SLURM_PROCID": "0"}, None),  # a one-task job step: one process
    ({"JAX_COORDINATOR_ADDRESS": "h:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "2"},
     dict(coordinator_address="h:1234", num_processes=4, process_id=2)),
    ({"WMDAGGER_COORDINATOR": "localhost:9", "WMDAGGER_NUM_PROCESSES": "2", "WMDAGGER_PROCESS_ID": "0"},
     dict(coordinator_address="localhost:9", num_processes=2, process_id=0)),
    # JAX's names win over the launchers' when both are set
    ({"JAX_COORDINATOR_ADDRESS": "a:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1",
      "WMDAGGER_COORDINATOR": "b:2", "WMDAGGER_NUM_PROCESSES": "8", "WMDAGGER_PROCESS_ID": "7"},
     dict(coordinator_address="a:1", num_processes=2, process_id=1)),
    ({"JAX_COORDINATOR_ADDRESS": "a:1", "SLURM_NTASKS": "8"}, {}),  # the ids from JAX's cluster detection
    ({"SLURM_NTASKS": "16", "SLURM_PROCID": "3"}, {}),
    ({"OMPI_COMM_WORLD_SIZE": "2"}, {}),
])
def test_multiprocess_env(env, expected):
  assert parallel.multiprocess_env(env) == expected


@pytest.mark.parametrize("env,names", [
    ({"JAX_COORDINATOR_ADDRESS": "a:1", "JAX_NUM_PROCESSES": "2"}, "JAX_NUM_PROCESSES and JAX_PROCESS_ID"),
    ({"WMDAGGER_COORDINATOR": "a:1", "WMDAGGER_NUM_PROCESSES": "two", "WMDAGGER_PROCESS_ID": "0"},
     "WMDAGGER_NUM_PROCESSES and WMDAGGER_PROCESS_ID"),
])
def test_incomplete_environment_is_named(env, names):
  with pytest.raises(ValueError, match=names):
    parallel.multiprocess_env(env)


def test_mesh_is_one_auto_data_axis_over_every_device():
  mesh = parallel.make_mesh()
  assert mesh.axis_names == (parallel.DATA_AXIS,) and mesh.devices.size == jax.device_count()
  assert mesh.axis_types == (jax.sharding.AxisType.Auto,)
  assert sorted(d.id for d in mesh.devices.flat) == sorted(d.id for d in jax.devices())
  sharded = parallel.shard_batch({"x": jax.numpy.arange(4.0 * jax.device_count())}, mesh)
  assert sharded["x"].sharding == parallel.data_sharding(mesh)


@pytest.fixture
def restore_compilation_cache():
  """JAX's cache directory and threshold put back after the test (one process, one cache)."""
  from jax.experimental.compilation_cache import compilation_cache as cc
  before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
  yield
  cc.reset_cache()
  jax.config.update("jax_compilation_cache_dir", before[0])
  jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])


def test_compilation_cache_keeps_programs_and_moves_between_directories(tmp_path, restore_compilation_cache):
  """A program compiled with the cache at A is written there and loaded back (a cache hit, JAX's own
  event) once the in-memory caches are cleared; pointing the cache at B afterwards writes to B."""
  hits = []

  def listen(name, **_):
    if name.endswith("cache_hits"):
      hits.append(name)

  jax.monitoring.register_event_listener(listen)
  try:
    _cache_round_trip(tmp_path, hits)
  finally:
    jax.monitoring.unregister_event_listener(listen)


def _cache_round_trip(tmp_path, hits):
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # even this small program is kept
  assert parallel.use_compilation_cache("") == (jax.config.jax_compilation_cache_dir or None)  # '' changes nothing
  a = tmp_path / "a"
  assert parallel.use_compilation_cache(a) == str(a.resolve()) and a.is_dir()
  f = lambda x: jax.numpy.sin(x) * 3.0 + 1.0  # noqa: E731
  x = jax.numpy.arange(7.0)
  jax.jit(f)(x).block_until_ready()
  assert any(a.iterdir()), "nothing written to the cache directory"
  jax.clear_caches()
  n = len(hits)
  jax.jit(f)(x).block_until_ready()
  assert len(hits) > n, "the second compilation did not load from the cache"
  b = tmp_path / "b"
  parallel.use_compilation_cache(b)
  jax.jit(lambda x: jax.numpy.cos(x) - 2.0)(x).block_until_ready()
  assert any(b.iterdir()) and jax.config.jax_compilation_cache_dir == str(b.resolve())


@pytest.mark.parametrize("files, cap", [
    ({}, None),  # no cgroup files: the affinity mask alone
    ({"cpu.max": "max 100000\n"}, None),  # v2, no quota
    ({"cpu.max": "150000 100000\n"}, 2),  # v2, 1.5 CPUs: rounded up
    ({"cpu.max": "100000 100000\n"}, 1),
    ({"cpu/cpu.cfs_quota_us": "-1\n", "cpu/cpu.cfs_period_us": "100000\n"}, None),  # v1, no quota
    ({"cpu/cpu.cfs_quota_us": "300000\n", "cpu/cpu.cfs_period_us": "100000\n"}, 3),  # v1, 3 CPUs
    ({"cpu.max": "garbage"}, None),  # unreadable: ignored
])
def test_host_cpus_is_the_affinity_mask_capped_by_the_cgroup_quota(tmp_path, files, cap):
  for name, text in files.items():
    f = tmp_path / "sys" / "fs" / "cgroup" / name
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text(text)
  mask = len(os.sched_getaffinity(0))
  assert parallel.host_cpus(str(tmp_path)) == (mask if cap is None else min(mask, cap))
  assert parallel.host_cpus() >= 1
