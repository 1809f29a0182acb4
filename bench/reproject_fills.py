"""The filter stage's reprojection: two calls (inpainted, then the world model's frames in the holes)
against one pass with fills=(None, frames), on a run directory's demos and plan tiled to N clips (random
frames stand in for the world model's: the cost does not depend on them). Prints the device, both times
and their ratio, and checks that the outputs are equal.
  python bench/reproject_fills.py RUN_DIR [N]    # e.g. a tiny run's workdir, 512
"""
import os
import platform
import sys
import time

import numpy as np

from wmdagger_jax.aggregation import reproject
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.data import rlds


def main(run: str, n: int) -> None:
  demos = rlds.read_episodes(f"{run}/collect/demos")
  plan = Plan.load(f"{run}/synthesize/plan.npz")
  plan = plan.take(np.resize(np.arange(len(plan)), n))  # the clips repeated to n
  frames = np.random.default_rng(0).integers(0, 256, plan.actions.shape[:2] + demos[0]["image"].shape[1:],
                                             dtype=np.uint8)
  print(f"device: cpu {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
        f"clips {len(plan)}, frames {frames.shape}")
  reproject.reprojected_pivots(demos, plan)  # compiles the plane maps
  for rnd in range(2):
    t = time.perf_counter()
    inpainted = reproject.reprojected_pivots(demos, plan)
    filled = reproject.reprojected_pivots(demos, plan, fill=frames)
    two = time.perf_counter() - t
    t = time.perf_counter()
    both = reproject.reprojected_pivots(demos, plan, fills=(None, frames))
    one = time.perf_counter() - t
    if not (np.array_equal(both[0], inpainted) and np.array_equal(both[1], filled)):
      raise SystemExit("the one pass's frames differ from the two calls'")
    print(f"round {rnd}: two calls {two:.2f} s, one pass {one:.2f} s, ratio {two / one:.2f}x, outputs equal")


if __name__ == "__main__":
  main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 512)
