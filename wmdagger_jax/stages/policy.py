"""Stage `policy`: trains one policy per method of `eval.methods` on that method's training set.

Each method (methods/: name, label, tasks, how it builds its training set) gets the same policy
(training/policy.py: architecture, optimiser, steps, initial weights from the seed), so methods
differ only in their data. A method with config `overrides` (the ablations no_dir, no_play) builds
its data from a nested pipeline run in out_dir/variants/<method>/ with that override, whose
collect/tokenizer/world_model/synthesize are links to this run's stages wherever the override
leaves their fingerprint unchanged, so only what differs is recomputed.

Outputs: out_dir/<method>/ (training/policy.py's layout: policy.json, params/, ckpt/), what a
method writes besides (`Method.outputs`, variants/<method>/), out_dir/methods.json. A method whose
directory already holds policy.json is complete (resume); otherwise its training resumes from its
checkpoint; an interrupted run resumed with another eval.methods keeps the methods it finished that
are still listed (a per-method stage: pipeline.py). Re-run with another eval.methods once complete (and
run.overwrite=True), the stage links every method the last complete run trained with the same inputs
(policy.json's `reuse_key`: pipeline.method_fingerprint) and trains only the others.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

from wmdagger_jax import config as wm_config
from wmdagger_jax import methods, pipeline, profiling, rundir
from wmdagger_jax.rundir import RunDir
from wmdagger_jax.training import policy as policy_lib

SHARED_STAGES = ("collect", "tokenizer", "world_model", "synthesize")


def variant_dir(out_dir, method: str) -> pathlib.Path:
  return pathlib.Path(out_dir) / rundir.VARIANTS_DIR / method


def variant_config(config, method: methods.Method):
  """The config of `method`'s nested run: `config` with `method.overrides`, running collect..filter;
  with policy.ablation_ground_truth off, a nested run that synthesises its own clips does so without
  the simulator's replay (synthesis.ground_truth)."""
  cfg = config.copy_and_resolve_references()
  cfg.unlock()
  for key, value in method.overrides.items():
    sec, name = key.split(".")
    cfg[sec][name] = value
  if not config.policy.ablation_ground_truth:  # only where the nested run synthesises its own clips:
    specs = pipeline.registered_stages()       # one that links the run's keeps the run's replay
    if pipeline.fingerprints(cfg, specs).get("synthesize") != pipeline.fingerprints(config, specs).get("synthesize"):
      cfg.synthesis.ground_truth = False
  cfg.run.stages = "collect,tokenizer,world_model,synthesize,filter"
  cfg.run.overwrite, cfg.run.rerun = False, ""
  cfg.lock()
  return cfg


def run_variant(ctx, method: methods.Method) -> RunDir:
  """Runs collect..filter of this config with `method.overrides` (`variant_config`) in
  out_dir/variants/<method>/, linking this run's completed stages whose fingerprint the override does
  not change; returns the variant's RunDir."""
  cfg = variant_config(ctx.config, method)
  sub = variant_dir(ctx.out_dir, method.name)
  rundir.link_matching_stages(cfg, [ctx.workdir], sub, SHARED_STAGES)
  pipeline.run(cfg, sub, echo=lambda msg: print(f"[policy/{method.name}] {msg}"))
  return RunDir(sub, reader=ctx.name)


def outputs(method: methods.Method) -> list[str]:
  """What a method leaves in out_dir besides out_dir/<method>/ (linked with it when reused)."""
  return [*method.outputs, *([f"{rundir.VARIANTS_DIR}/{method.name}"] if method.overrides else [])]


def _reusable(ctx, method: methods.Method, key: str) -> bool:
  """Links `method`'s policy (and its outputs) from this stage's previous complete outputs if it was
  trained with the same inputs (`reuse_key`); True if it did."""
  meta = ctx.workdir / ctx.name / method.name / policy_lib.META_FILE
  if ctx.rerun or not meta.exists() or json.loads(meta.read_text()).get("reuse_key") != key:
    return False
  pipeline.link_outputs(ctx.workdir / ctx.name, ctx.out_dir, [*outputs(method), method.name])  # policy.json last
  return True


def train_methods(ctx, names) -> dict:
  """Trains (or reuses, or finds complete) the policy of every method in `names`; returns
  methods.json's content: per method its training-set facts and training summary."""
  base = methods.Inputs(config=ctx.config, run=RunDir(ctx.workdir, reader=ctx.name), demos=[],
                        out_dir=ctx.out_dir, log=ctx.log.write, progress=ctx.progress)
  base.demos = base.run.demos()
  if wm_config.policy_reads_tokenizer(ctx.config):  # every method's images (or copies) through this run's tokenizer
    base.tokenizer_dir = base.run.stage_dir("tokenizer")
  out = {}
  for name in names:
    method = methods.get(name)
    mdir = ctx.out_dir / name
    key = pipeline.method_fingerprint(ctx.config, ctx.name, name)
    reused = not (mdir / policy_lib.META_FILE).exists() and _reusable(ctx, method, key)
    if (mdir / policy_lib.META_FILE).exists():  # completed before an interrupt, or reused
      meta = json.loads((mdir / policy_lib.META_FILE).read_text())
      if meta.get("reuse_key") != key:  # the pipeline resumes a run only where every listed method's key holds
        raise pipeline.StageError(
            f"{mdir} holds a policy of method {name!r} trained with other inputs (reuse_key "
            f"{meta.get('reuse_key')!r}, this run's {key!r}): re-run with --config.run.rerun={ctx.name}")
      out[name] = {**meta.get("data", {}), **meta["summary"], **({"reused": True} if reused else {})}
      continue
    t0 = time.time()
    with profiling.compile_stats() as compiled:  # the method's share of the stage's compile time
      if method.overrides:
        inputs = dataclasses.replace(base, run=run_variant(ctx, method))
      elif method.reads is not None:  # the stages its reuse key covers, and no other
        inputs = dataclasses.replace(base, run=RunDir(ctx.workdir, reader=f"method {name!r}", allowed=method.reads))
      else:
        inputs = base
      episodes, facts = method.build(inputs)
      t_build = time.time()
      log = lambda step, values, m=name: ctx.log.write(f"policy.{m}", step, values)  # noqa: E731
      prog = lambda **kw: ctx.progress(**{**kw, "desc": f"{name} {kw.get('desc', '')}".strip()})  # noqa: E731
      summary = policy_lib.train_policy(episodes, mdir, ctx.config, seed=ctx.config.seed, log=log, progress=prog,
                                        extra_meta={"method": name, "data": facts, "reuse_key": key},
                                        tokenizer_dir=base.tokenizer_dir)
    # seconds: the method's wall time, of which build_seconds making its training set (a nested run, a
    # generator, compositing) and compile_seconds JAX compiling (both parts)
    out[name] = {**facts, **summary, "seconds": round(time.time() - t0, 1), "build_seconds": round(t_build - t0, 1),
                 "compile_seconds": compiled.summary().get("compile_seconds")}
  return out


@pipeline.stage("policy", sections=("seed", "sim", "data", "policy", "eval.methods"), deps=("collect", "synthesize", "filter"),
                per_method=True)
def run(ctx) -> dict:
  per_method = train_methods(ctx, wm_config.methods(ctx.config))
  ctx.write_json(rundir.METHODS_JSON, per_method)
  return {"methods": per_method}
