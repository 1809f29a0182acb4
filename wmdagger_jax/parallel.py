"""One code path for 1 device, N devices and N hosts: a mesh over every device, batches sharded on
its `data` axis, parameters replicated (docs/scaling.md).

Every jitted step is `jax.jit` with `NamedSharding`s over the mesh that `make_mesh` builds with
`jax.make_mesh`; XLA's SPMD partitioner inserts the gradient all-reduce. `jax.pmap` is not used: JAX
keeps it in maintenance mode, with jit + shardings as its successor.

`initialize()` calls `jax.distributed.initialize()` only when the environment says the run is
multi-process (`multiprocess_env`, in this order):
  JAX_COORDINATOR_ADDRESS=host:port with JAX_NUM_PROCESSES and JAX_PROCESS_ID  (JAX's own names;
      JAX_LOCAL_DEVICE_IDS, JAX_COORDINATOR_PORT and JAX_COORDINATOR_BIND_ADDRESS are read by JAX)
  WMDAGGER_COORDINATOR=host:port with WMDAGGER_NUM_PROCESSES and WMDAGGER_PROCESS_ID  (the launchers')
  JAX_COORDINATOR_ADDRESS alone, or a cluster JAX detects itself (a SLURM job step or an Open MPI
      launch with more than one task): `jax.distributed.initialize()` fills in the rest.
On one process it does nothing.

`configure_xla()` is the one process-wide side effect of the package: the entry points (train.py,
sweep.py, the notebooks' first cell, the tests' conftest) call it before JAX starts its backends.
"""

from __future__ import annotations

import math
import os
import pathlib

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA_AXIS = "data"
_initialized = False
# (coordinator, number of processes, process id) variable names, in the order they are looked for
_EXPLICIT = (("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"),
             ("WMDAGGER_COORDINATOR", "WMDAGGER_NUM_PROCESSES", "WMDAGGER_PROCESS_ID"))


def multiprocess_env(env=None) -> dict | None:
  """The jax.distributed.initialize() arguments the environment asks for ({} = let JAX detect them),
  or None for one process. ValueError naming the variables when a set of them is incomplete."""
  env = os.environ if env is None else env
  for coord, num, pid in _EXPLICIT:
    if coord not in env:
      continue
    if num not in env and pid not in env and coord.startswith("JAX_"):
      return {}  # JAX reads the address itself; the cluster (SLURM, Open MPI, ...) gives the ids
    try:
      return dict(coordinator_address=env[coord], num_processes=int(env[num]), process_id=int(env[pid]))
    except (KeyError, ValueError) as e:
      raise ValueError(f"{coord} is set, so {num} and {pid} must be integers too ({e!r} is missing or not "
                       f"an integer)") from None
  for count in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
    try:
      if int(env.get(count, "1")) > 1:
        return {}  # jax's cluster detection fills in the coordinator and ids
    except ValueError:
      pass
  return None


CPU_FLAG = "--xla_cpu_multi_thread_eigen=false"


def backends_started() -> bool:
  """Whether JAX has created its backends (after which XLA_FLAGS is no longer read)."""
  try:
    from jax._src import xla_bridge  # private: whether the backends exist yet (no public API says)
    return bool(getattr(xla_bridge, "_backends", None))
  except ImportError:  # the private module moved: assume not started
    return False


def configure_xla() -> bool:
  """Adds CPU_FLAG to XLA_FLAGS unless WMDAGGER_KEEP_XLA_FLAGS is set or JAX's backends have started
  (then it is too late); returns whether XLA_FLAGS holds it. CPU only (GPU backends ignore it): a
  belt for XLA:CPU's Eigen pool beside the real guard against the MJX deadlock, the cap of 8 envs
  per jitted call (sim.expert.safe_batch); BENCHMARKS.md has its measured cost (none seen)."""
  if os.environ.get("WMDAGGER_KEEP_XLA_FLAGS") or backends_started():
    return CPU_FLAG.split("=")[0] in os.environ.get("XLA_FLAGS", "")
  flags = os.environ.get("XLA_FLAGS", "")
  if CPU_FLAG.split("=")[0] not in flags:
    flags = (flags + " " + CPU_FLAG).strip()
  os.environ["XLA_FLAGS"] = flags
  return True


def compilation_cache_dir() -> str | None:
  """The directory of JAX's persistent compilation cache in this process (None: none set)."""
  return jax.config.jax_compilation_cache_dir or None


def use_compilation_cache(path) -> str | None:
  """Points JAX's persistent compilation cache at directory `path` (created if missing): programs that
  took over a second to compile are kept there, so a resumed run, a sweep's next cell or another
  stage compiling the same program loads them instead (BENCHMARKS.md has the measured saving). An
  empty `path` changes nothing. Returns the directory in use (None: no cache). A cache JAX already
  opened elsewhere in this process is closed first (one process, one cache directory)."""
  if not path:
    return compilation_cache_dir()
  path = str(pathlib.Path(path).expanduser().resolve())
  if compilation_cache_dir() == path:
    return path
  pathlib.Path(path).mkdir(parents=True, exist_ok=True)
  from jax.experimental.compilation_cache import compilation_cache as cc  # lazy: used by the run's start only
  cc.reset_cache()  # forget a cache opened at another directory (it reopens at the new one on first use)
  cc.set_cache_dir(path)
  return path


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
  """A 1-D mesh with axis `data` over every device of every process (or over `devices`), built by
  `jax.make_mesh` (which orders devices for the interconnect). The axis is Auto: shardings are set on
  jit's inputs and outputs and XLA propagates them, as the steps are written for."""
  devices = list(jax.devices() if devices is None else np.asarray(devices).reshape(-1))
  return jax.make_mesh((len(devices),), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,),
                       devices=devices)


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


def sync_processes(tag: str) -> None:
  """Waits for every process of a multi-process run (nothing on one process): what the main process
  wrote or renamed before it is then there for all of them to read."""
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils  # noqa: PLC0415
    multihost_utils.sync_global_devices(tag)


def host_cpus(root: str = "/") -> int:
  """How many CPUs this process may run on at once: the CPUs of its affinity mask (a SLURM step's or a
  taskset's), fewer when the cgroup's CPU quota (a container's `--cpus`: cgroup v2 cpu.max, or v1
  cpu.cfs_quota_us / cpu.cfs_period_us) allows less, at least 1. os.cpu_count() counts the host's every
  CPU, so a thread pool sized by it oversubscribes a container. root: the file system the cgroup files
  are read from (tests pass a fake one)."""
  try:
    n = len(os.sched_getaffinity(0))
  except (AttributeError, OSError):  # not Linux
    n = os.cpu_count() or 1
  base = pathlib.Path(root) / "sys" / "fs" / "cgroup"
  quota = None
  try:
    q, period = (base / "cpu.max").read_text().split()[:2]
    if q != "max":
      quota = int(q) / int(period)
  except (OSError, ValueError):
    try:
      q = int((base / "cpu" / "cpu.cfs_quota_us").read_text())
      if q > 0:
        quota = q / int((base / "cpu" / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
      pass
  if quota is not None and quota > 0:
    n = min(n, math.ceil(quota))
  return max(1, n)
