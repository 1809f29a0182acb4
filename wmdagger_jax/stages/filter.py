"""Stage `filter`: the consistency-guided filter over the synthesised clips, and D_virtual.

Inputs: collect/demos, tokenizer/ + world_model/ (the "tokenizer" encoder and the ground truth's
round trip), synthesize/ (plan, shards). Outputs (out_dir): the layout of aggregation/virtual.py
(d_virtual/, filter.npz, filter.json with aggregation/fidelity.py's ground-truth evaluation, figures/).
"""

from __future__ import annotations

from wmdagger_jax import pipeline
from wmdagger_jax.aggregation import virtual
from wmdagger_jax.rundir import RunDir


@pipeline.stage("filter", sections=("seed", "sim", "data", "tokenizer", "world_model", "synthesis", "filter"),
                deps=("collect", "tokenizer", "world_model", "synthesize"))
def run(ctx) -> dict:
  run_dir = RunDir(ctx.workdir, reader=ctx.name)
  return virtual.run_filter(ctx.config, run_dir.expert_demos(), run_dir.stage_dir("synthesize"), ctx.out_dir,
                            lambda: run_dir.world_model()[:2])  # loaded only if an encoder or the truth needs it
