"""parallel: which environments start multi-process JAX (JAX's own variables, the launchers', clusters
JAX detects), and the mesh that jax.make_mesh builds. The 2-process run itself is tests/test_multihost.py
(slow); the 4-device sharded training step is tests/training/test_training.py."""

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
