"""The filter stage's host-side ground-truth metrics at the gpu config's size (1500 clips x 16 frames at
64 px, random uint8 frames): rollout.psnr against the float64 formula it replaced, and
fidelity.change_fidelity with the copy of I_m given once ([N, H, W, 3], blurred once) against the same
copy repeated over the clip's 16 frames. Both pairs must agree exactly; prints one JSON line each.

  python bench/filter_metrics.py [--clips 1500] [--frames 16] [--size 64]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from wmdagger_jax.aggregation import fidelity, rollout


def psnr_float64(pred, true) -> np.ndarray:
  """rollout.psnr before 2026-12-23: float64 temporaries of the whole array."""
  mse = np.mean((np.asarray(pred, np.float64) - np.asarray(true, np.float64)) ** 2, axis=(-3, -2, -1))
  return np.where(mse > 0, 10.0 * np.log10(255.0 ** 2 / np.maximum(mse, 1e-12)), 100.0)


def timed(fn, *args):
  t0 = time.perf_counter()
  out = fn(*args)
  return out, time.perf_counter() - t0


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--clips", type=int, default=1500)
  ap.add_argument("--frames", type=int, default=16)
  ap.add_argument("--size", type=int, default=64)
  a = ap.parse_args()
  rng = np.random.default_rng(0)
  shape = (a.clips, a.frames, a.size, a.size, 3)
  true = rng.integers(0, 256, shape, dtype=np.uint8)
  frames = rng.integers(0, 256, shape, dtype=np.uint8)
  pivot = true[:, 0].copy()
  host = f"{platform.processor() or platform.machine()}, numpy {np.__version__}"
  copy = np.broadcast_to(pivot[:, None], shape)
  for name, x in (("world_model", frames), ("copy_pivot", copy)):
    old, t_old = timed(psnr_float64, x, true)
    new, t_new = timed(rollout.psnr, x, true)
    print(json.dumps({"what": f"psnr {name}", "host": host, "shape": list(shape), "float64_s": round(t_old, 3),
                      "integer_s": round(t_new, 3), "speedup": round(t_old / t_new, 1),
                      "identical": bool(np.array_equal(old, new))}))
  rep, t_rep = timed(fidelity.change_fidelity, {"copy_pivot": copy, "world_model": frames}, true, pivot)
  held, t_held = timed(fidelity.change_fidelity, {"copy_pivot": pivot, "world_model": frames}, true, pivot)
  print(json.dumps({"what": "change_fidelity (copy of I_m + one source)", "host": host, "shape": list(shape),
                    "repeated_s": round(t_rep, 3), "held_s": round(t_held, 3), "speedup": round(t_rep / t_held, 2),
                    "identical": rep == held}))


if __name__ == "__main__":
  main()
