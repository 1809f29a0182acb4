"""Stage `synthesize`: corrective action plans over the task demos, rolled out by the world model.

Inputs: collect/demos (the expert episodes), tokenizer/ + world_model/. Outputs (out_dir): the
layout of aggregation/synthesis.py (plan.npz, shards/shard_*.npz with the simulator's true frames for
sim demos, synthesis.json); a restarted stage skips the shards already on disk.
"""

from __future__ import annotations

from wmdagger_jax import pipeline
from wmdagger_jax.aggregation import synthesis
from wmdagger_jax.rundir import RunDir


@pipeline.stage("synthesize", sections=("seed", "sim", "data", "tokenizer", "world_model", "synthesis"),
                deps=("collect", "tokenizer", "world_model"))
def run(ctx) -> dict:
  run_dir = RunDir(ctx.workdir, reader=ctx.name)
  demos = run_dir.expert_demos()
  return synthesis.synthesize(ctx.config, demos, ctx.out_dir, world_model=run_dir.world_model(),
                              replay=synthesis.ground_truth_replay(ctx.config, demos), progress=ctx.progress,
                              log=lambda step, values: ctx.log.write("synthesize", step, values))
