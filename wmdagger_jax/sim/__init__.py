"""MJX simulation: scenes, the env contract (`env`), the JAX renderer (`render`), tasks with scripted
experts (`tasks`), expert/play rollouts (`expert`, `play`) and closed-loop evaluation (`evaluate`).

CPU note: with jax/jaxlib 0.10.2 on a 2-core machine, jitted MJX rollouts (scan of vmapped
`mjx.step` + render) deadlocked in XLA:CPU's thread pool, even at 16 envs (measured here:
0 % CPU, all threads parked). Single-threaded Eigen with intra-op parallelism 1 ran the same
program. So, unless WMDAGGER_KEEP_XLA_FLAGS is set, importing this package before JAX has started
its backends adds those two CPU-only flags to XLA_FLAGS (they do not affect GPU backends).
"""

import os as _os


def _cpu_flags():
  if _os.environ.get("WMDAGGER_KEEP_XLA_FLAGS"):
    return
  try:
    from jax._src import xla_bridge as _xb
    if getattr(_xb, "_backends", None):
      return  # too late: backends already initialised
  except Exception:  # pragma: no cover - private API moved
    pass
  flags = _os.environ.get("XLA_FLAGS", "")
  for f in ("--xla_cpu_multi_thread_eigen=false", "intra_op_parallelism_threads=1"):
    if f.split("=")[0] not in flags:
      flags = (flags + " " + f).strip()
  _os.environ["XLA_FLAGS"] = flags


_cpu_flags()
