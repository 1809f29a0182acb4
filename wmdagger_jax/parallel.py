"""One code path for 1 device, N devices and N hosts: a mesh over every device, batches sharded on
its `data` axis, parameters replicated.

`initialize()` calls `jax.distributed.initialize()` only when the environment says the run is
multi-process: explicit variables (WMDAGGER_COORDINATOR=host:port, WMDAGGER_NUM_PROCESSES,
WMDAGGER_PROCESS_ID) or a SLURM job step with more than one task. On one process it does nothing.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"
_initialized = False


def multiprocess_env() -> dict | None:
  """The jax.distributed.initialize() arguments the environment asks for, or None (one process)."""
  env = os.environ
  if "WMDAGGER_COORDINATOR" in env:
    try:
      return dict(coordinator_address=env["WMDAGGER_COORDINATOR"],
                  num_processes=int(env["WMDAGGER_NUM_PROCESSES"]),
                  process_id=int(env["WMDAGGER_PROCESS_ID"]))
    except (KeyError, ValueError) as e:
      raise ValueError("WMDAGGER_COORDINATOR is set, so WMDAGGER_NUM_PROCESSES and WMDAGGER_PROCESS_ID must "
                       f"be integers too ({e})") from None
  if int(env.get("SLURM_NTASKS", "1")) > 1 and "SLURM_PROCID" in env:
    return {}  # jax's SLURM cluster detection fills in the coordinator and ids
  return None


def initialize() -> None:
  """Initialises multi-process JAX if the environment asks for it (idempotent)."""
  global _initialized
  if _initialized:
    return
  kwargs = multiprocess_env()
  if kwargs is not None:
    jax.distributed.initialize(**kwargs)
  _initialized = True


def make_mesh(devices=None) -> Mesh:
  """A 1-D mesh with axis `data` over every device of every process."""
  devices = np.asarray(jax.devices() if devices is None else devices)
  return Mesh(devices.reshape(-1), (DATA_AXIS,))


def data_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis split over `data`; other axes whole."""
  return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def check_divisible(batch_size: int, mesh: Mesh, name: str) -> None:
  n = mesh.devices.size
  if batch_size % n:
    raise ValueError(f"{name}={batch_size} must be divisible by the number of devices ({n})")


def shard_batch(batch, mesh: Mesh):
  """Places a host-local numpy batch (this process's part of the global batch) on the mesh.

  On one process this is a device_put with the data sharding; on several, each process passes its
  own rows and `jax.make_array_from_process_local_data` assembles the global array.
  """
  sharding = data_sharding(mesh)
  if jax.process_count() == 1:
    return jax.device_put(batch, sharding)
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batch)


def is_main_process() -> bool:
  return jax.process_index() == 0
