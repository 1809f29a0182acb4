"""Stage `world_model`: trains EAC-WM's video DiT on latent windows of demos (+ play data).

Inputs: collect/ (episodes; play data unless world_model.use_play_data=False), tokenizer/.
Outputs (out_dir): the layout of training/world_model.py (checkpoints/, params/, world_model.json,
samples/step_*.png); RunDir.world_model() loads it.
"""

from __future__ import annotations

from wmdagger_jax import pipeline
from wmdagger_jax.rundir import RunDir
from wmdagger_jax.training import world_model as world_model_lib


@pipeline.stage("world_model", sections=("seed", "sim", "data", "tokenizer", "world_model"),
                deps=("collect", "tokenizer"))
def run(ctx) -> dict:
  run_dir = RunDir(ctx.workdir, reader=ctx.name)
  episodes = run_dir.training_episodes(include_play=ctx.config.world_model.use_play_data)
  return world_model_lib.train_world_model(ctx.config, episodes, run_dir.stage_dir("tokenizer"), ctx.out_dir,
                                           log=lambda step, values: ctx.log.write("world_model", step, values),
                                           progress=ctx.progress)
