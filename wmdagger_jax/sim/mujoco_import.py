"""`from wmdagger_jax.sim.mujoco_import import mjx`: MuJoCo MJX, imported without its two lines about
an absent warp backend.

MJX 3.17 prints "Failed to import warp: No module named 'warp'" (and the same for its bundled
mujoco_warp) on every import when the optional warp backend is not installed. The project uses
impl="jax" only, so those two lines say nothing; they are dropped here, and only when the cause is
that warp is absent. Anything else mjx prints at import (a broken warp install included) passes.
"""

from __future__ import annotations

import contextlib
import io
import sys

_WARP_ABSENT = ("Failed to import warp: No module named 'warp'",
                "Failed to import mujoco_warp: No module named 'warp'")


def drop_warp_absent(text: str) -> str:
  """`text` without the lines of _WARP_ABSENT (the exact messages of a missing warp)."""
  return "".join(ln for ln in text.splitlines(keepends=True) if ln.rstrip("\n") not in _WARP_ABSENT)


def _import_quietly():
  if "mujoco.mjx" in sys.modules:
    return
  buf = io.StringIO()
  try:
    with contextlib.redirect_stdout(buf):
      import mujoco.mjx  # noqa: F401  (the import whose output is filtered: the point of this module)
  finally:
    sys.stdout.write(drop_warp_absent(buf.getvalue()))


_import_quietly()

from mujoco import mjx  # noqa: E402  (already imported above; this binds the name)
