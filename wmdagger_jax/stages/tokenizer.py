"""Stage `tokenizer`: trains the KL-VAE on every frame of the task demos and play data.

Inputs: collect/demos/ and collect/play/ (RunDir.training_episodes). Outputs (out_dir): the layout of
training/tokenizer.py (checkpoints/, params/, tokenizer.json, reconstructions.png).
"""

from __future__ import annotations

import numpy as np

from wmdagger_jax import pipeline
from wmdagger_jax.rundir import RunDir
from wmdagger_jax.training import tokenizer as tokenizer_lib


# the frames it trains on are collect's (its fingerprint carries sim and the collect keys)
@pipeline.stage("tokenizer", sections=("seed", "tokenizer"), deps=("collect",))
def run(ctx) -> dict:
  episodes = RunDir(ctx.workdir, reader=ctx.name).training_episodes(include_play=True)
  frames = np.concatenate([np.asarray(ep["image"]) for ep in episodes])
  return tokenizer_lib.train_tokenizer(ctx.config, frames, ctx.out_dir, progress=ctx.progress,
                                       log=lambda step, values: ctx.log.write("tokenizer", step, values))
