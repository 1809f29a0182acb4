"""Whether the deviation frames, mirrored, could stand in for the recovery frames (issue 15's
"re-using the deviation frames reversed for the recovery"): the recovery pose a'_{k+j} is exactly the
deviation pose a'_{k-j} (aggregation/corrective.recovery_actions), so in a static scene with an arm
that reaches its commands the two frames would be equal. Reads a run directory's synthesis shards
(with the simulator's true frames) and prints, per recovery step j = 1..k-1, the mean PSNR of

  true_mirror  true deviation frame k-j against the true recovery frame k+j (the option's ceiling)
  wm_recovery  the world model's recovery frame against the true one (what the paper keeps)
  wm_mirror    the world model's deviation frame k-j against the true recovery frame k+j

  python bench/mirror_check.py RUN_DIR [--out result.json]
"""

import argparse
import glob
import json
import os

import numpy as np

from wmdagger_jax import workdir
from wmdagger_jax.aggregation.rollout import psnr


def main(argv=None):
  ap = argparse.ArgumentParser()
  ap.add_argument("run_dir")
  ap.add_argument("--out", default="")
  a = ap.parse_args(argv)
  files = sorted(glob.glob(os.path.join(a.run_dir, "synthesize", "shards", "shard_*.npz")))
  if not files:
    raise SystemExit(f"{a.run_dir}/synthesize/shards: no shard_*.npz (a complete synthesize stage was expected)")
  parts = [dict(np.load(f)) for f in files]
  if "true_frames" not in parts[0]:
    raise SystemExit(f"{files[0]} holds no true_frames: the run was synthesised with synthesis.ground_truth=False")
  true = np.concatenate([p["true_frames"] for p in parts])
  wm = np.concatenate([p["frames"] for p in parts])
  n, k = len(true), true.shape[1] // 2
  rec = true[:, k:2 * k - 1]  # true recovery frames k+1 .. 2k-1
  mirror = lambda x: x[:, k - 2::-1][:, :k - 1]  # noqa: E731  deviation frames k-1 .. 1
  res = {"run_dir": a.run_dir, "clips": int(n), "k": int(k), "image": list(true.shape[2:4]),
         "true_mirror": psnr(mirror(true), rec).mean(0).round(2).tolist(),
         "wm_recovery": psnr(wm[:, k:2 * k - 1], rec).mean(0).round(2).tolist(),
         "wm_mirror": psnr(mirror(wm), rec).mean(0).round(2).tolist()}
  print(json.dumps(res))
  if a.out:
    workdir.write_json(a.out, res, indent=1)
  return res


if __name__ == "__main__":
  main()
