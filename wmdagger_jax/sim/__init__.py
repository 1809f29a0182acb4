"""MJX simulation: scenes, the env contract (`env`), the JAX renderer (`render`), tasks with scripted
experts (`tasks`), expert/play rollouts (`expert`, `play`) and closed-loop evaluation (`evaluate`).

CPU note: with jax/jaxlib 0.10.2 on a 2-core machine, jitted MJX rollouts (scan of vmapped
`mjx.step` + render) deadlocked in XLA:CPU's thread pool at 16+ envs (0 % CPU, all threads parked);
what avoids it is the cap of 8 envs per jitted call (`expert.safe_batch`), not a flag: with the
flag below it still deadlocked at 32 and 100 envs. Unless WMDAGGER_KEEP_XLA_FLAGS is set, importing
this package before JAX has started its backends adds `--xla_cpu_multi_thread_eigen=false` to
XLA_FLAGS (CPU only; GPU backends ignore it), kept as a belt for the Eigen pool.

Cost, measured here (2026-12-13, jax 0.10.2): none we could see. XLA:CPU's thunk runtime runs its
own intra-op pool whatever the flag says: a 1024^2 matmul chain and a conv gradient spread their
CPU time over >= 4 threads with and without the flag, and the tiny world model's train step,
compiled with and without the option in one process (`compiler_options=`), took the same CPU time
(2.0 s / step each) and the same wall time (interleaved A/B, 3 rounds, load 5-6). So the flag is
not why CPU training is slow, and scoping it to the sim's programs (possible:
`jax.jit(..., compiler_options={"xla_cpu_multi_thread_eigen": False})`) would buy nothing.
(An earlier `intra_op_parallelism_threads=1` here was not an XLA flag at all: XLA ignores a bare
token after a `--flag`, and aborts with "Could not open file" when it comes first. Removed.)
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
  f = "--xla_cpu_multi_thread_eigen=false"
  if f.split("=")[0] not in flags:
    flags = (flags + " " + f).strip()
  _os.environ["XLA_FLAGS"] = flags


_cpu_flags()


# MJX 3.17 prints "Failed to import warp: No module named 'warp'" (and the same for its bundled
# mujoco_warp) on every import when the optional warp backend is not installed. The project uses
# impl="jax" only, so those two lines say nothing; they are dropped here, and only when the cause is
# that warp is absent. Anything else mjx prints at import (a broken warp install included) passes.
_WARP_ABSENT = ("Failed to import warp: No module named 'warp'",
                "Failed to import mujoco_warp: No module named 'warp'")


def _import_mjx_quietly():
  import contextlib
  import io
  import sys
  if "mujoco.mjx" in sys.modules:
    return
  buf = io.StringIO()
  try:
    with contextlib.redirect_stdout(buf):
      import mujoco.mjx  # noqa: F401
  finally:
    sys.stdout.write(drop_warp_absent(buf.getvalue()))


def drop_warp_absent(text: str) -> str:
  """`text` without the lines of _WARP_ABSENT (the exact messages of a missing warp)."""
  return "".join(ln for ln in text.splitlines(keepends=True) if ln.rstrip("\n") not in _WARP_ABSENT)


_import_mjx_quietly()
