"""What the EMA's bias correction (training/state.ema_decay_at) changes: the tokenizer's reconstruction
PSNR of its EMA weights (the ones used downstream), same data, seed and steps, correction off vs on.

  python -m wmdagger_jax.train --config configs/push.py:tiny --config.run.stages=collect --workdir W
  python bench/ema_bias_correction.py --collect W/collect --out bench/results/ema_bias_correction.json

Settings (ema_decay, steps): the tiny variant's (0.99, 300: the uncorrected EMA keeps 0.99^300 = 5 %
of the initialisation) and the gpu variant's decay at the tiny steps (0.999, 300: 74 %; the gpu
variant's own 1000 steps leave 37 %).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from wmdagger_jax import config as wm_config  # noqa: E402
from wmdagger_jax.rundir import RunDir  # noqa: E402
from wmdagger_jax.training.tokenizer import train_tokenizer  # noqa: E402


def main(argv=None):
  p = argparse.ArgumentParser()
  p.add_argument("--collect", required=True, help="a completed collect stage directory")
  p.add_argument("--out", default=None)
  p.add_argument("--settings", default="0.99:300,0.999:300", help="ema_decay:steps,...")
  a = p.parse_args(argv)
  episodes = RunDir(pathlib.Path(a.collect).parent).training_episodes(include_play=True)
  frames = np.concatenate([np.asarray(ep["image"]) for ep in episodes])
  rows = []
  for setting in a.settings.split(","):
    decay, steps = float(setting.split(":")[0]), int(setting.split(":")[1])
    for corrected in (False, True):
      c = wm_config.base_config(variant="tiny")
      c.tokenizer.update(ema_decay=decay, steps=steps, ema_bias_correction=corrected, checkpoint_every=10 ** 6)
      c.run.progress = False
      wm_config.validate_config(c)
      t0 = time.process_time()
      with tempfile.TemporaryDirectory() as d:
        s = train_tokenizer(c, frames, d)
      rows.append({"ema_decay": decay, "steps": steps, "bias_correction": corrected,
                   "init_weight_uncorrected": round(decay ** steps, 4), "recon_psnr_db": s["recon_psnr_db"],
                   "cpu_s": round(time.process_time() - t0, 1)})
      print(json.dumps(rows[-1]), flush=True)
  if a.out:
    with open(a.out, "w") as f:
      json.dump({"frames": int(len(frames)), "rows": rows}, f, indent=1)


if __name__ == "__main__":
  main()
