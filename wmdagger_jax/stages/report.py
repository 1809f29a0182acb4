"""Stage `report`: DIR/report/{report.json, report.md, plots/, videos/, figures/} and copies of
report.json and report.md at DIR/ (docs/DESIGN.md: `DIR/report.json`).

Inputs: evaluate/results.json (per-method success flags), policy/methods.json (training-set facts),
the `_stage.json` summaries of every completed upstream stage, evaluate/videos and the stages'
figures (report.py's build_report). Sweeps: if `DIR/sweeps/<axis>/<value>/evaluate/results.json` files exist
(written by `wmdagger_jax.sweep`), they become the report's sweep tables and plots.
"""

from __future__ import annotations

from wmdagger_jax import pipeline
from wmdagger_jax import report as wm_report


@pipeline.stage("report", sections=("seed", "sim", "data", "policy", "eval"), deps=("evaluate",))
def run(ctx) -> dict:
  # TensorBoard: left the world model's clip, right the simulator's frames for the same actions
  rep = wm_report.build_report(ctx.config, ctx.workdir, ctx.out_dir,
                               log_clip=lambda i, clip: ctx.log.clip("report", f"synthesised_vs_true_{i}", clip))
  wm_report.write_report(rep, ctx.out_dir)
  if ctx.is_main:
    wm_report.copy_to_workdir(rep, ctx.workdir, md_dir=ctx.out_dir)
  return {m: {"success_rate": e["success_rate"], "ci95": e["ci95"], "n_episodes": e["n_episodes"]}
          for m, e in rep["methods"].items()}
