"""The reprojection's sampling on the device (this checkout) against an earlier revision's (the
sampling per frame on the host, cv2.remap in a thread pool of os.cpu_count() workers), on a run
directory's demos and plan tiled to N clips (random frames stand in for the world model's). Prints the
device, the host's CPUs, both revisions' times for the inpainted and the filled frames in one pass
(the filter stage's call) and for the filled frames alone (the composite methods' call), their ratios,
and how far the outputs differ (the sampling's float rounding against OpenCV's).
  python bench/reproject_sampling.py RUN_DIR [N] [--views V] [--old REV_OR_FILE]   # default 4c5cf2d
--old: a git revision, or the path of that revision's reproject.py (where the checkout has no .git, e.g. a
copy made by `git show 4c5cf2d:wmdagger_jax/aggregation/reproject.py > reproject_4c5cf2d.py`).
"""
import argparse
import dataclasses
import importlib.util
import os
import pathlib
import subprocess
import tempfile
import time

import jax
import numpy as np

from wmdagger_jax import parallel
from wmdagger_jax.aggregation import reproject
from wmdagger_jax.aggregation.corrective import Plan
from wmdagger_jax.data import rlds


def old_module(rev: str):
  """aggregation/reproject.py as it was at git revision rev (or in the file rev), imported under another
  name."""
  if pathlib.Path(rev).is_file():
    path = pathlib.Path(rev)
  else:
    root = pathlib.Path(__file__).resolve().parents[1]
    got = subprocess.run(["git", "-C", str(root), "show", f"{rev}:wmdagger_jax/aggregation/reproject.py"],
                         capture_output=True, text=True)
    if got.returncode:
      raise SystemExit(f"--old {rev}: neither a file nor a revision git can show ({got.stderr.strip()})")
    path = pathlib.Path(tempfile.mkdtemp()) / "reproject_old.py"
    path.write_text(got.stdout)
  spec = importlib.util.spec_from_file_location("reproject_old", path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("run_dir")
  ap.add_argument("n", nargs="?", type=int, default=1500)
  ap.add_argument("--views", type=int, default=1)
  ap.add_argument("--old", default="4c5cf2d")
  a = ap.parse_args()
  demos = rlds.read_episodes(f"{a.run_dir}/collect/demos")
  plan = Plan.load(f"{a.run_dir}/synthesize/plan.npz")
  plan = plan.take(np.resize(np.arange(len(plan)), a.n))
  frames = np.random.default_rng(0).integers(0, 256, plan.actions.shape[:2] + demos[0]["image"].shape[1:],
                                             dtype=np.uint8)
  old = old_module(a.old)
  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; host CPUs: os.cpu_count() {os.cpu_count()}, "
        f"parallel.host_cpus() {parallel.host_cpus()}; clips {a.n}, frames {frames.shape}, views {a.views}")
  calls = {"inpainted + filled": (None, frames), "filled": (frames,)}
  for mod in (old, reproject):  # compiles
    mod.reprojected_pivots(demos, plan.take(np.arange(2)), views=a.views, fills=(None, frames[:2]))
  out = {}
  for rnd in range(2):
    for what, fills in calls.items():
      times = {}
      for name, mod in (("old", old), ("new", reproject)):
        t = time.perf_counter()
        out[name] = mod.reprojected_pivots(demos, plan, views=a.views, fills=fills)
        times[name] = time.perf_counter() - t
      print(f"round {rnd}, {what}: old {times['old']:.2f} s, new {times['new']:.2f} s, "
            f"ratio {times['old'] / times['new']:.2f}x", flush=True)
  for i, what in enumerate(("filled",)):
    d = np.abs(out["old"][i].astype(np.int16) - out["new"][i].astype(np.int16))
    print(f"{what}: pixels differing {(d.max(-1) > 0).mean():.2e}, largest difference {d.max()}")


if __name__ == "__main__":
  main()
