"""Stage `policy`: trains one policy per method of `eval.methods` on that method's training set.

Training sets (the paper's "Policy Training": D_aug = D ∪ D_virtual):
  bc                    D (collect/demos) only
  wm_dagger             D ∪ D_virtual (filter/d_virtual: the kept clips' recovery phases)
  wm_dagger_no_filter   D ∪ the recovery phase of every synthesised clip (synthesize/ shards, no filter)
  wm_dagger_no_dir      D ∪ D_virtual of a synthesis with synthesis.min_angle_deg = 0
  wm_dagger_no_play     D ∪ D_virtual of a world model trained with world_model.use_play_data = False
                        (both: a nested pipeline run in out_dir/variants/<method>/ with that override;
                        its collect/tokenizer/world_model are links to this run's stages wherever the
                        override leaves their fingerprint unchanged, so only what differs is recomputed)
  oracle_wm             D ∪ the same clips with the simulator's frames instead of the world model's
  oracle_wm_roundtrip   (diagnostic) oracle_wm's frames through the tokenizer round trip: the blur of
                        the latent space alone, with the true dynamics
  copy_pivot            (diagnostic) the same clips and labels with every recovery frame replaced by the
                        real pivot frame I_m: what the labels are worth without any displacement in the
                        frames (a world model must beat this to carry information the policy uses)
  dmd, dagger_oracle    wmdagger_jax/baselines (their own data builders)

Every policy has the same architecture, optimiser, steps and initial weights (seed), so methods differ
only in their data. Outputs: out_dir/<method>/ (policy_training layout: policy.json, params/, ckpt/),
out_dir/methods.json. A method whose directory already holds policy.json is complete (resume);
otherwise its training resumes from its checkpoint. Re-run with another eval.methods (and
run.overwrite=True), the stage links every method the last complete run trained with the same inputs
(policy.json's `reuse_key`: pipeline.method_fingerprint) and trains only the others.
"""

from __future__ import annotations

import json
import pathlib
import time

from wmdagger_jax import config as wm_config
from wmdagger_jax import pipeline
from wmdagger_jax import policy_training

WM_METHODS = ("wm_dagger", "wm_dagger_no_filter", "wm_dagger_no_dir", "wm_dagger_no_play")
BASELINES = ("dmd", "dagger_oracle", "oracle_wm")
VARIANT_OVERRIDES = {"wm_dagger_no_dir": {"synthesis.min_angle_deg": 0.0},
                     "wm_dagger_no_play": {"world_model.use_play_data": False}}
SHARED_STAGES = ("collect", "tokenizer", "world_model", "synthesize")


def load_demos(collect_dir) -> list[dict]:
  """The task demonstrations D (collect/demos), in memory."""
  from wmdagger_jax.data import rlds
  d = pathlib.Path(collect_dir) / "demos"
  if not d.exists():
    raise FileNotFoundError(f"{d} does not exist: the collect stage writes the task demos there")
  eps = rlds.read_episodes(str(d))
  if not eps:
    raise ValueError(f"{d} holds no episodes")
  return eps


def load_d_virtual(filter_dir) -> list[dict]:
  """D_virtual written by the filter stage (filter/d_virtual; none kept -> [])."""
  from wmdagger_jax.data import rlds
  d = pathlib.Path(filter_dir) / "d_virtual"
  if not d.exists():
    if not (pathlib.Path(filter_dir) / "filter.npz").exists():
      raise FileNotFoundError(f"{filter_dir} holds neither d_virtual/ nor filter.npz: is it a filter stage?")
    return []
  eps = rlds.read_episodes(str(d))
  bad = [i for i, ep in enumerate(eps) if ep["source"] != "virtual"]
  if bad:
    raise ValueError(f"{d}: episode {bad[0]} has source={eps[bad[0]]['source']!r}, expected 'virtual'")
  return eps


def all_clips(config, demos, synth_dir, filter_dir, frames_key: str = "frames", frames=None) -> list[dict]:
  """The recovery phase of EVERY synthesised clip (no filtering) as virtual episodes; frames_key
  "frames" (world model) or "true_frames" (the simulator's replay of the same actions), or `frames`
  [N, 2k, H, W, 3] given directly."""
  import numpy as np
  from wmdagger_jax.aggregation import rollout
  synth_dir, filter_dir = pathlib.Path(synth_dir), pathlib.Path(filter_dir)
  with np.load(synth_dir / "plan.npz") as z:
    plan = {k: z[k] for k in z.files}
  n = len(plan["pivot"])
  if frames is None:
    shards = rollout.read_shards(synth_dir / "shards", -(-n // config.synthesis.shard_size))
    if frames_key not in shards:
      raise KeyError(frames_key)
    frames = shards[frames_key]
  with np.load(filter_dir / "filter.npz") as z:
    sim = z["similarity"]
  enc = json.loads((filter_dir / pipeline.MARKER).read_text())["summary"].get("encoder", "?")
  return [rollout.virtual_episode(demos[plan["episode"][r]], plan, r, frames[r],
                                  continuation=config.synthesis.continuation_steps, similarity=float(sim[r]),
                                  encoder=enc) for r in range(n)]


def run_variant(ctx, method: str) -> pathlib.Path:
  """Runs collect..filter of this config with VARIANT_OVERRIDES[method] in out_dir/variants/<method>/,
  linking this run's completed stages whose fingerprint the override does not change; returns the
  variant's filter dir."""
  cfg = ctx.config.copy_and_resolve_references()
  cfg.unlock()
  for key, value in VARIANT_OVERRIDES[method].items():
    sec, name = key.split(".")
    cfg[sec][name] = value
  cfg.run.stages = "collect,tokenizer,world_model,synthesize,filter"
  cfg.run.overwrite, cfg.run.rerun = False, ""
  cfg.lock()
  sub = ctx.out_dir / "variants" / method
  from wmdagger_jax import sweep
  sweep.link_matching_stages(cfg, [ctx.workdir], sub, SHARED_STAGES)
  pipeline.run(cfg, sub, echo=lambda msg: print(f"[policy/{method}] {msg}"))
  return sub / "filter"


def training_set(ctx, method: str, demos: list[dict]) -> tuple[list[dict], dict]:
  """(episodes to train `method` on, facts about them for the summary)."""
  if method == "bc":
    return demos, {"demos": len(demos), "virtual": 0}
  if method == "wm_dagger":
    virtual = load_d_virtual(ctx.input_dir("filter"))
  elif method == "wm_dagger_no_filter":
    virtual = all_clips(ctx.config, demos, ctx.input_dir("synthesize"), ctx.input_dir("filter"))
  elif method in VARIANT_OVERRIDES:
    virtual = load_d_virtual(run_variant(ctx, method))
  elif method in ("oracle_wm", "oracle_wm_roundtrip", "copy_pivot"):
    from wmdagger_jax.baselines import oracle_wm
    virtual = oracle_wm.virtual_episodes(ctx, demos, frames=method)
  if method in WM_METHODS or method in ("oracle_wm", "oracle_wm_roundtrip", "copy_pivot"):
    return demos + virtual, {"demos": len(demos), "virtual": len(virtual)}
  if method == "dagger_oracle":
    from wmdagger_jax.baselines import dagger
    return dagger.training_set(ctx, demos)
  if method == "dmd":
    from wmdagger_jax.baselines import dmd
    return dmd.training_set(ctx, demos)
  raise ValueError(f"eval.methods: unknown method {method!r}; expected one of {wm_config.METHODS}")


def _reusable(ctx, method: str, key: str) -> bool:
  """Links `method`'s policy (and its `_aux_dirs`) from this stage's previous complete outputs if it
  was trained with the same inputs (`reuse_key`); True if it did."""
  meta = ctx.workdir / ctx.name / method / policy_training.META_FILE
  if ctx.rerun or not meta.exists() or json.loads(meta.read_text()).get("reuse_key") != key:
    return False
  pipeline.link_outputs(ctx.workdir / ctx.name, ctx.out_dir, [*_aux_dirs(method), method])  # policy.json last
  return True


def _aux_dirs(method: str) -> list[str]:
  """What a method leaves in out_dir besides out_dir/<method>/ (linked with it when reused)."""
  if method in VARIANT_OVERRIDES:
    return [f"variants/{method}"]
  if method == "dmd":
    from wmdagger_jax.baselines import dmd
    return [dmd.GENERATOR_DIR]
  if method == "dagger_oracle":
    from wmdagger_jax.baselines import dagger
    return [dagger.ROUNDS_DIR]
  return []


def train_methods(ctx, methods) -> dict:
  demos = load_demos(ctx.input_dir("collect"))
  out = {}
  for method in methods:
    mdir = ctx.out_dir / method
    key = pipeline.method_fingerprint(ctx.config, ctx.name, method)
    reused = not (mdir / policy_training.META_FILE).exists() and _reusable(ctx, method, key)
    if (mdir / policy_training.META_FILE).exists():  # completed before an interrupt, or reused
      meta = json.loads((mdir / policy_training.META_FILE).read_text())
      out[method] = {**meta.get("data", {}), **meta["summary"], **({"reused": True} if reused else {})}
      continue
    t0 = time.time()
    episodes, facts = training_set(ctx, method, demos)
    log = lambda step, values, m=method: ctx.log.write(f"policy.{m}", step, values)
    prog = lambda **kw: ctx.progress(**{**kw, "desc": f"{method} {kw.get('desc', '')}".strip()})
    summary = policy_training.train_policy(episodes, mdir, ctx.config, seed=ctx.config.seed, log=log,
                                           progress=prog, extra_meta={"method": method, "data": facts,
                                                       "reuse_key": key})
    out[method] = {**facts, **summary, "seconds": round(time.time() - t0, 1)}
  return out


@pipeline.stage("policy", sections=("seed", "sim", "data", "policy", "eval.methods"), deps=("collect", "synthesize", "filter"))
def run(ctx) -> dict:
  methods = wm_config.methods(ctx.config)
  per_method = train_methods(ctx, methods)
  ctx.write_json("methods.json", per_method)
  return {"methods": per_method}
