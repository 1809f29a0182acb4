"""MJX simulation: scenes, the env contract (`env`), the JAX renderer (`render`), tasks with scripted
experts (`tasks`), expert/play rollouts (`expert`, `play`) and closed-loop evaluation (`evaluate`).

CPU: jitted MJX rollouts deadlock in XLA:CPU's thread pool at 16+ envs per call on a 2-core machine
(jax 0.10.2); `expert.safe_batch` caps every MJX batch at 8 envs on the CPU backend, which is what
avoids it. The entry points also set `--xla_cpu_multi_thread_eigen=false` before JAX starts
(`parallel.configure_xla`), kept as a belt for the Eigen pool; importing this package sets nothing.
"""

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
